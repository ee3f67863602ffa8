"""The live driver: sources, the pipeline from blocks to paced frames on each sink, the worker, the clocks."""
