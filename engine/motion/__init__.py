"""Motion and rigs: skeletons, BVH, SMPL, resampling, cleaning at import, and bone rotations for avatars."""
