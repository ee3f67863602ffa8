"""The live driver: sources, the pipeline from blocks to paced frames on each sink, the engine thread, the clocks."""
