"""The ResNet baseline's tensors: its input rows (:class:`PoseSet`, :func:`pose_set`) and its
pose predictions (:func:`predict_pose`).

The input is the signed-log field of :meth:`pirnet.scaling.Scaling.resnet_in`, the output
the pose of :meth:`~pirnet.scaling.Scaling.resnet_pose`; its loss and training loop are
:mod:`pirnet.training`'s (:func:`~pirnet.training.resnet_loss`,
:func:`~pirnet.training.fit_resnet`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .scaling import Scaling


@dataclass
class PoseSet:
    """ResNet training rows: scaled inputs and the true poses."""

    x: torch.Tensor  # (M, 3, r, c)
    pose: torch.Tensor  # (M, 6)

    def __len__(self) -> int:
        return int(self.x.shape[0])


def pose_set(scaling: Scaling, B: np.ndarray, pose: np.ndarray, valid=None, dtype=torch.float32) -> PoseSet:
    Bt = torch.as_tensor(np.nan_to_num(np.asarray(B, dtype=np.float64)))
    if valid is not None:  # a masked reading reads as zero field
        v = np.asarray(valid, bool)
        v = v[..., None] if v.ndim == 2 else v
        Bt = Bt * torch.as_tensor(np.broadcast_to(v, Bt.shape).copy())
    return PoseSet(scaling.resnet_in(Bt).to(dtype), torch.as_tensor(np.asarray(pose), dtype=dtype))


def predict_pose(net, scaling: Scaling, B: np.ndarray, valid=None, batch: int = 4096) -> np.ndarray:
    """ResNet pose estimates (M, 6) from fields (M, N, 3)."""
    dt = next(net.parameters()).dtype
    ps = pose_set(scaling, B, np.zeros((len(B), 6)), valid, dtype=dt)
    out = []
    with torch.no_grad():
        for i in range(0, len(ps), batch):
            out.append(scaling.resnet_pose(net(ps.x[i:i + batch])).double().numpy())
    return np.concatenate(out) if out else np.zeros((0, 6))
