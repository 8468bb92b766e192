"""``get_model(name, **kwargs)``: explicit dispatch from a model name to its constructor.

Names: "vtp" (VTPNet with a ``VTPHead`` preset), "voxelpose" (VTPNet with the V2V
``PoseRegressionNet``), and the single stages "cpn", "vtp_head", "prn", "v2v".
"""

from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn

from vtp_jax.models.cpn import CuboidProposalNet
from vtp_jax.models.detector import VTPNet
from vtp_jax.models.prn import PoseRegressionNet
from vtp_jax.models.v2v import V2VNet
from vtp_jax.models.vtp_head import vtp_head_preset


def _vtp(*, num_joints: int, head_preset: str = "released",
         head_options: Mapping[str, Any] | None = None, **net_kwargs) -> VTPNet:
    head = vtp_head_preset(head_preset, num_joints, **dict(head_options or {}))
    return VTPNet(head=head, **net_kwargs)


def _voxelpose(*, num_joints: int, head_options: Mapping[str, Any] | None = None,
               **net_kwargs) -> VTPNet:
    return VTPNet(head=PoseRegressionNet(num_joints, **dict(head_options or {})), **net_kwargs)


def _vtp_head(*, num_joints: int, preset: str = "released", **overrides) -> nn.Module:
    return vtp_head_preset(preset, num_joints, **overrides)


MODELS: dict[str, Callable[..., nn.Module]] = {
    "vtp": _vtp,
    "voxelpose": _voxelpose,
    "cpn": CuboidProposalNet,
    "vtp_head": _vtp_head,
    "prn": PoseRegressionNet,
    "v2v": V2VNet,
}


def get_model(name: str, **kwargs) -> nn.Module:
    """Builds model ``name`` from keyword arguments (see the constructors in ``MODELS``).

    Example: ``get_model("vtp", num_joints=17, head_preset="cpu-tiny", capture_grid=...,
    cube_grid=..., input_wh=(960, 512))``.
    """
    if name not in MODELS:
        raise ValueError(f"get_model (vtp_jax/models/registry.py): unknown model {name!r}; "
                         f"expected one of {sorted(MODELS)}")
    return MODELS[name](**kwargs)
