"""Training: configs and their keys, the loop (train), LSR's stages (lsr), the teacher store, metrics logs. May
import core, data, occlusion, synthetic, nn, evaluation."""
