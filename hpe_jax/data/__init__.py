"""Datasets as data: the input pipeline, crops, images, label formats, folders of image + label pairs and
the official release's layouts. May import core (building a dataset is hpe_jax.builds' part)."""
