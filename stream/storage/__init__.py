"""Files: audio decoding, the library file, checkpoints, loading an engine, atomic writes, previews, importers."""
