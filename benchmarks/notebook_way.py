"""What the official notebooks do, in torch + Pillow (``Test_Latent_Datasets.ipynb``): natsorted images
paired by position with their labels, ``Resize(N) + CenterCrop(224) + ToTensor + Normalize`` on PIL
images, the network in eval mode, ``softmax . idx * 3 - 99``, MAE per angle over the faces with every
|label| <= 99. The independent reference of ``tests/test_reproduce.py`` and the baseline of
``benchmarks.reproduce``; it imports nothing of hpe_jax."""

from __future__ import annotations

import glob

import natsort
import numpy as np
import scipy.io
from PIL import Image

MEAN, STD = np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)


def notebook_transform(path: str, resize: int) -> np.ndarray:
    """transforms.Compose([Resize(resize), CenterCrop(224), ToTensor(), Normalize(ImageNet)])."""
    img = Image.open(path).convert("RGB")
    w, h = img.size
    ow, oh = (resize, int(resize * h / w)) if w <= h else (int(resize * w / h), resize)
    if (ow, oh) != (w, h):
        img = img.resize((ow, oh), Image.BILINEAR)
    top, left = int(round((oh - 224) / 2.0)), int(round((ow - 224) / 2.0))
    x = np.asarray(img.crop((left, top, left + 224, top + 224)), np.float32) / 255.0
    return ((x - MEAN) / STD).transpose(2, 0, 1)


def notebook_biwi_pose(path: str) -> list[float]:
    """datasets.new_BIWI: the pose file's rows, transposed, Hopenet's Euler formula (degrees)."""
    rows = []
    for line in open(path):
        line = line.strip("\n").split(" ")
        if line[0] != "":
            rows.append([float(nb) for nb in line if nb != ""])
    r = np.transpose(np.array(rows)[:3, :])
    roll = -np.arctan2(r[1][0], r[0][0]) * 180 / np.pi
    yaw = -np.arctan2(-r[2][0], np.sqrt(r[2][1] ** 2 + r[2][2] ** 2)) * 180 / np.pi
    pitch = np.arctan2(r[2][1], r[2][2]) * 180 / np.pi
    return [yaw, pitch, roll]


def notebook_aflw_pose(path: str) -> list[float]:
    pitch, yaw, roll = scipy.io.loadmat(path)["Pose_Para"][0][:3] * 180 / np.pi
    return [yaw, pitch, roll]


def notebook_eval(
    net, image_glob: str, pose_paths: list[str], resize: int, read_pose, id_of, batch_size: int = 8
) -> dict:
    """The notebook's loop: natsorted images paired by position with ``pose_paths``, a sample with any
    |label| > 99 skipped before the network sees it, softmax . idx * 3 - 99, MAE per angle. The notebook's
    ``DataLoader`` has ``batch_size=1``; other sizes give the same figures."""
    import torch

    image_paths = natsort.natsorted(glob.glob(image_glob))
    assert len(image_paths) == len(pose_paths) > 0
    idx = torch.arange(66, dtype=torch.float32)
    kept = []
    for image, pose in zip(image_paths, pose_paths):
        label = np.array(read_pose(pose))
        if not np.any(np.abs(label) > 99):
            kept.append((image, pose, label))
    preds, errors = {}, []
    for start in range(0, len(kept), batch_size):
        chunk = kept[start : start + batch_size]
        x = torch.from_numpy(np.stack([notebook_transform(i, resize) for i, _, _ in chunk]))
        with torch.no_grad():
            _, logits = net(x)
            angles = torch.stack([torch.sum(torch.softmax(l, dim=1) * idx, 1) * 3 - 99 for l in logits], 1).numpy()
        for (_, pose, label), a in zip(chunk, angles):
            preds[id_of(pose)] = a
            errors.append(np.abs(a - label))
    err = np.array(errors)
    return {
        "preds": preds,
        "yaw": err[:, 0].mean(),
        "pitch": err[:, 1].mean(),
        "roll": err[:, 2].mean(),
        "count": len(errors),
    }


def load_hopenet(path):
    """A Hopenet-layout ResNet-50 snapshot (``torch.save(state_dict)``), as the notebook loads it, in eval mode."""
    import torch

    from benchmarks.torch_resnet import TorchBottleneck, TorchResNet

    net = TorchResNet(TorchBottleneck, (3, 4, 6, 3), hopenet=True)
    net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return net.eval()


def main(argv=None) -> int:
    """``python -m benchmarks.notebook_way MANUAL_ROOT MODELS_DIR``: every ``*.pkl`` on the official AFLW2000
    clean and occluded folders, as the notebook evaluates them (``benchmarks.reproduce``'s baseline)."""
    import argparse
    from pathlib import Path

    p = argparse.ArgumentParser(prog="python -m benchmarks.notebook_way")
    p.add_argument("manual", type=Path)
    p.add_argument("models", type=Path)
    p.add_argument("--batch", type=int, default=1, help="1: the notebook's DataLoader(batch_size=1)")
    args = p.parse_args(argv)
    aflw = args.manual / "aflw2000_3d"
    poses = natsort.natsorted(glob.glob(str(aflw / "AFLW2000-3D" / "AFLW2000" / "*.mat")))
    for model in sorted(args.models.glob("*.pkl")):
        net = load_hopenet(model)
        for folder in ("AFLW2000_3D_Full_Faces", "Data_Ocluded_AFLW2000_Full_Faces"):
            m = notebook_eval(
                net, str(aflw / folder / "*.jpg"), poses, 260, notebook_aflw_pose, lambda q: q, batch_size=args.batch
            )
            print(f"{model.name} {folder}: yaw {m['yaw']:.3f} pitch {m['pitch']:.3f} roll {m['roll']:.3f}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
