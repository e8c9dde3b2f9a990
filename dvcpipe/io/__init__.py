"""Reading and writing: tables, stacks, displacement results; every write is atomic.

Public surface
--------------
read_decay_table(path) → DataFrame
    A tidy ``cell, r_um, u_um`` decay table, validated, indexed by line number.
atomic_path(path), atomic_dir(path), check_outputs_free(paths, overwrite)
    Atomic-write helpers used by every stage.
"""

from dvcpipe.io.atomic import atomic_dir, atomic_path, check_outputs_free
from dvcpipe.io.tables import DECAY_COLUMNS, read_decay_table

__all__ = [
    "DECAY_COLUMNS",
    "atomic_dir",
    "atomic_path",
    "check_outputs_free",
    "read_decay_table",
]
