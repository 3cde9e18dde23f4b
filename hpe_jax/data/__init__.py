"""Datasets: TFDS access, the input pipeline, crops, images, label formats and the official release's layouts.
May import core (the builders in data_builders/ are looked up by name at run time)."""
