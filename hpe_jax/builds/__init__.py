"""Built datasets: the TFDS builders of data_builders/ looked up by name, built on first use (from the
manual downloads, pasting the run's occluders), opened as random-access sources. May import core, data,
synthetic and occlusion, as the builders it loads do; the only hpe_jax folder that loads data_builders."""
