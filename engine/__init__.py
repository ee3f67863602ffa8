"""Pure computation for ChoreoGraph: data, features, models, selection, warping, graph, blending, metrics."""
