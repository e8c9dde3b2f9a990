name: dvcpipe
display_name: dvcpipe
contributions:
  commands:
    - id: dvcpipe.get_reader
      python_name: dvcpipe.viewer.reader:napari_get_reader
      title: Open a dvcpipe displacement store
  readers:
    - command: dvcpipe.get_reader
      filename_patterns: ["*.zarr", "*.npz"]
      accepts_directories: true
