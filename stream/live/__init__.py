"""The live room: audio sources, the pipeline from blocks to paced frames, the engine thread and the clocks."""
