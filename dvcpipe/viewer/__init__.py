"""Looking at results in napari: a reader plugin for displacement stores, and a viewer.

Public surface
--------------
store_layers(path, *, vector_scale=None, reference=True) -> list[tuple]
    napari LayerData tuples ``(data, kwargs, layer_type)`` for a correlate store (``.zarr``
    directory or ``.npz``): the reference volume (when the store's ``inputs`` attribute
    names files that can be read), the displacement vectors and the correlation quality.
    Plain Python: needs no napari.
napari_get_reader(path)
    The npe2 reader hook (manifest ``napari.yaml``, entry point ``napari.manifest``):
    `store_layers` for a dvcpipe store, None for anything else.
show_store(path, *, vector_scale=None, viewer=None) -> napari.Viewer
    Open a store in a napari viewer (needs the ``napari`` extra).

World coordinates are (t, z, y, x): t is the time-point index k (stack k + 1 against
stack 0), z, y, x are µm from the centre of voxel (0, 0, 0), as on a `DisplacementField`
grid, so the three layers overlay one another.
"""

from dvcpipe.viewer.reader import napari_get_reader, show_store, store_layers

__all__ = ["napari_get_reader", "show_store", "store_layers"]
