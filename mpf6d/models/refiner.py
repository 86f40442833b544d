"""PoseRefiner: DenseFusion's iterative refiner with MPF6D's two extra pyramid-style layers.

One iteration: the cloud is transformed into the current estimate's frame (x ↦ Rᵀ(x − t)), the
network predicts a residual pose (R_d, t_d) of the object in that frame from the transformed points
and the per-point appearance embedding, and the estimate becomes (R, t) ∘ (R_d, t_d). The input pose
is detached, as in DenseFusion, so each iteration learns its own correction.

Network (DenseFusion's ``PoseRefineNetFeat`` + heads): point branch 3 → 64 → 128, embedding branch
E → 64 → 128, concatenated at both depths (384 channels), 1×1 convs 512 → 1024, average pooling,
two MLP heads (1024 → 512 → 128 → C·4 | C·3), one output group per class. Our reading of "two extra
layers in the same pyramid style": two more 1×1 convs over the concatenation of the shallow
384-channel features and the deep 1024-channel ones, giving a deeper feature while keeping the
original-scale ones in view; the pooled deep and deeper features are concatenated (a two-level
pyramid of depths) before the heads.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from mpf6d.geometry import compose_poses, normalize_quaternion, quaternion_to_matrix
from mpf6d.models.heads import select_class
from mpf6d.models.pointnet import pointwise_mlp


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear + ReLU layers, then a last linear layer."""
    layers: list[nn.Module] = []
    c = in_dim
    for h in hidden:
        layers += [nn.Linear(c, h), nn.ReLU(inplace=True)]
        c = h
    layers.append(nn.Linear(c, out_dim))
    return nn.Sequential(*layers)


class PoseRefiner(nn.Module):
    """Residual pose from a cloud in the current estimate's frame and its per-point embedding.

    Args:
        emb_dim: channels E of the per-point appearance embedding.
        num_classes: objects (one output group each).
        point_dims: the two per-point layers of each branch (DenseFusion: 64, 128).
        global_dims: the layers before pooling (DenseFusion: 512, 1024).
        head_dims: hidden sizes of the heads (DenseFusion: 512, 128).
        extra_layers: MPF6D's two extra pyramid-style layers (False = DenseFusion's refiner).
        identity_init: start both heads' last layers at zero weights with the identity as bias (unit
            quaternion (1, 0, 0, 0), zero translation), so that an untrained refiner returns its input
            pose instead of a random one (the residual-branch idea of ``zero_init_residual``). False:
            PyTorch's default init of every layer, as DenseFusion.
    """

    # rows per class of each head's last layer (its output is class 1's group, class 2's, ...)
    CLASS_GROUPS = {"rotation": 4, "translation": 3}

    def __init__(self, emb_dim: int, num_classes: int, point_dims: Sequence[int] = (64, 128),
                 global_dims: Sequence[int] = (512, 1024), head_dims: Sequence[int] = (512, 128),
                 extra_layers: bool = True, identity_init: bool = False) -> None:
        super().__init__()
        p1, p2 = point_dims
        g1, g2 = global_dims
        self.conv1, self.e_conv1 = nn.Conv1d(3, p1, 1), nn.Conv1d(emb_dim, p1, 1)
        self.conv2, self.e_conv2 = nn.Conv1d(p1, p2, 1), nn.Conv1d(p1, p2, 1)
        shallow = 2 * p1 + 2 * p2
        self.deep = pointwise_mlp(shallow, (g1, g2))
        self.extra = pointwise_mlp(shallow + g2, (g1, g2)) if extra_layers else None
        pooled = 2 * g2 if extra_layers else g2
        self.rotation = mlp(pooled, head_dims, num_classes * 4)
        self.translation = mlp(pooled, head_dims, num_classes * 3)
        self.relu = nn.ReLU(inplace=True)
        if identity_init:
            self.reset_to_identity()

    def reset_to_identity(self) -> None:
        """Zero both heads' last layers and set their biases to the identity residual (each class's
        quaternion (1, 0, 0, 0), translation 0): the refiner then returns its input pose."""
        with torch.no_grad():
            for head in (self.rotation, self.translation):
                last = head[-1]
                last.weight.zero_()
                last.bias.zero_()
            self.rotation[-1].bias[0::self.CLASS_GROUPS["rotation"]] = 1.0  # w of each class's group

    def forward(self, points: Tensor, emb: Tensor, inst_class: Tensor) -> tuple[Tensor, Tensor]:
        """Residual pose: points ``(I, N, 3)`` (estimate frame, metres), emb ``(I, E, N)`` →
        quat ``(I, 4)`` unit (w, x, y, z), translation ``(I, 3)`` metres."""
        x = self.relu(self.conv1(points.transpose(1, 2)))
        e = self.relu(self.e_conv1(emb))
        f1 = torch.cat([x, e], dim=1)
        x, e = self.relu(self.conv2(x)), self.relu(self.e_conv2(e))
        shallow = torch.cat([f1, x, e], dim=1)
        deep = self.deep(shallow)
        pooled = deep.mean(dim=2)
        if self.extra is not None:
            deeper = self.extra(torch.cat([shallow, deep], dim=1))
            pooled = torch.cat([pooled, deeper.mean(dim=2)], dim=1)
        q = select_class(self.rotation(pooled), inst_class, self.CLASS_GROUPS["rotation"])
        t = select_class(self.translation(pooled), inst_class, self.CLASS_GROUPS["translation"])
        return normalize_quaternion(q), t

    def refine(self, points: Tensor, emb: Tensor, inst_class: Tensor, R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """One refinement iteration of poses (R ``(I, 3, 3)``, t ``(I, 3)``) given the camera-frame cloud
        ``(I, N, 3)``; the input pose is detached. Returns the composed (R ``(I, 3, 3)``, t ``(I, 3)``)."""
        R, t = R.detach(), t.detach()
        local = (points - t[:, None, :]) @ R  # Rᵀ (x − t), row-vector form
        dq, dt = self(local, emb, inst_class)
        return compose_poses(R, t, quaternion_to_matrix(dq), dt)
