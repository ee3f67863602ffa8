"""Choreography: the clip library and index, the engine step (selection, warping, graph), dances offline and live."""
