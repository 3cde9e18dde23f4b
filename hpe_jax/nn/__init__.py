"""The network and its math: ResNet (model), bins, losses, the XLA:CPU kernels, model exports (checkpoint). May
import core."""
