"""Digital volume correlation (DVC).

Public surface
--------------
DisplacementField
    The result: grid (µm), u (3, nz, ny, nx) µm, quality, valid, info.
"""

from dvcpipe.dvc.field import DisplacementField

__all__ = ["DisplacementField"]
