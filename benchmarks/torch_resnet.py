"""torchvision-layout reference networks in torch: the PyTorch side of ``benchmarks.train_step`` and the
reference of the weight-import tests (import only where torch is installed).

Defined with torchvision's exact module names and layout (torchvision does not import beside the CPU
torch build): Bottleneck v1.5 (stride on conv2), in-place ReLUs, and Hopenet (``fc_yaw`` / ``fc_pitch`` /
``fc_roll``).
"""

from __future__ import annotations

import torch

nn = torch.nn


class TorchBasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class TorchBottleneck(nn.Module):
    expansion = 4

    def __init__(self, inplanes, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # v1.5: stride on the 3x3
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


class TorchResNet(nn.Module):
    """torchvision.models.ResNet (``hopenet=False``) or Hopenet (``hopenet=True``)."""

    def __init__(self, block, layers, *, hopenet=False, num_bins=66):
        super().__init__()
        self.inplanes = 64
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = self._make_layer(block, 64, layers[0])
        self.layer2 = self._make_layer(block, 128, layers[1], 2)
        self.layer3 = self._make_layer(block, 256, layers[2], 2)
        self.layer4 = self._make_layer(block, 512, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        feat = 512 * block.expansion
        self.hopenet = hopenet
        if hopenet:
            self.fc_yaw = nn.Linear(feat, num_bins)
            self.fc_pitch = nn.Linear(feat, num_bins)
            self.fc_roll = nn.Linear(feat, num_bins)
            self.fc_finetune = nn.Linear(feat + 3, 3)  # vestigial in Hopenet, never called
        else:
            self.fc = nn.Linear(feat, 1000)

    def _make_layer(self, block, planes, blocks, stride=1):
        downsample = None
        if stride != 1 or self.inplanes != planes * block.expansion:
            downsample = nn.Sequential(
                nn.Conv2d(self.inplanes, planes * block.expansion, 1, stride, bias=False),
                nn.BatchNorm2d(planes * block.expansion),
            )
        layers = [block(self.inplanes, planes, stride, downsample)]
        self.inplanes = planes * block.expansion
        layers += [block(self.inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def latent(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(self.avgpool(x), 1)

    def forward(self, x):
        z = self.latent(x)
        if self.hopenet:
            return z, (self.fc_yaw(z), self.fc_pitch(z), self.fc_roll(z))
        return z, self.fc(z)


BLOCKS = {18: (TorchBasicBlock, (2, 2, 2, 2)), 34: (TorchBasicBlock, (3, 4, 6, 3)), 50: (TorchBottleneck, (3, 4, 6, 3))}


def make_torch_resnet(depth, *, hopenet, seed):
    """A randomly initialised network with realistic, non-trivial BatchNorm statistics, in eval mode."""
    block, layers = BLOCKS[depth]
    torch.manual_seed(seed)
    net = TorchResNet(block, layers, hopenet=hopenet)
    bns = [m for m in net.modules() if isinstance(m, nn.BatchNorm2d)]
    # Random affine parameters, then one train-mode pass with momentum=None: the running statistics
    # become real batch statistics of this network, non-trivial yet keeping activations well scaled.
    with torch.no_grad():
        for m in bns:
            m.momentum = None
            m.weight.uniform_(0.5, 1.5)
            m.bias.normal_(0.0, 0.1)
        net.train()
        net.latent(torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(seed)))
        for name in ("fc_yaw", "fc_pitch", "fc_roll"):
            if hasattr(net, name):  # latents reach ~100: keep the softmax away from one-hot
                getattr(net, name).weight.mul_(0.1)
    return net.eval()


def hopenet_angles(logits):
    """Hopenet's decoding (test_hopenet.py): softmax . idx * 3 - 99, per head."""
    idx = torch.arange(66, dtype=torch.float32)
    return torch.stack([torch.sum(torch.softmax(l, dim=1) * idx, 1) * 3 - 99 for l in logits], dim=1)
