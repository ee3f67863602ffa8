"""The ChoreoGraph Live service and all I/O: files, audio sources, sockets, clocks and the CLI."""
