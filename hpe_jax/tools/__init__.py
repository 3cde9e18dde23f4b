"""User tools: predict (faces, tracks, drawings). May import every other folder."""
