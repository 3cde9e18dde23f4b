"""The embedded synthetic world: rendered RGB-D heads with exact poses and synthetic recordings. May import core."""
