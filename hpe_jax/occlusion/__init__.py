"""Occlusion: occluders cut from RGB-D recordings, the occluder library, pasting, coverage, face detection. May
import core, data and synthetic (the default library is cut from synthetic recordings)."""
