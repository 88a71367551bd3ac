"""Export a trained DynamicsNet as TorchScript with its metadata inside.

The file is ``torch.jit.save`` output with ``dnctl/metadata.json`` (ModelMetadata) as an extra file: plain
``torch.jit.load`` runs it anywhere (``module(image, joint, torques)``, ``module.encode``,
``module.decode``), and model/loading.py reads the metadata back. The module is scripted, not traced, so
the shape checks in net.py survive, and it is saved in eval mode (batch norm uses its running statistics).
The write is atomic: a half-written model never replaces a good one.
"""
from __future__ import annotations

import copy
import os
import tempfile
from pathlib import Path

import torch

from model.config import PerceptionConfig
from model.loading import (METADATA_FILE, DatasetIdentity, ModelMetadata, TrainingRecord, ValidationMetrics,
                           load_model, quiet_torchscript, replace_refusal)
from model.net import DynamicsNet


def script(net: DynamicsNet) -> torch.jit.ScriptModule:
    """A scripted copy of ``net`` in eval mode on the CPU (``net`` itself is left as it was)."""
    eager = copy.deepcopy(net).cpu().eval()
    with quiet_torchscript():
        return torch.jit.script(eager)


def make_metadata(net: DynamicsNet, tau_max, *, rate_hz: float = 30.0, beta: float = 0.5,
                  perception: PerceptionConfig = PerceptionConfig(), datasets: tuple[DatasetIdentity, ...] = (),
                  metrics: ValidationMetrics | None = None, training: TrainingRecord | None = None,
                  reverse: tuple[bool, ...] = (), zero_offset_rad: tuple[float, ...] = ()) -> ModelMetadata:
    """The metadata of ``net`` (sizes and normalisation read from it). tau_max: (M,) Nm or one value for all.
    reverse, zero_offset_rad: the motors' directions and zeros (rad) in the training data (empty: not known).

    An untrained model for plumbing checks is one call of ``export_untrained``.
    """
    tau = torch.as_tensor(tau_max, dtype=torch.float64).flatten()
    tau = tau.expand(net.num_actuators) if tau.numel() == 1 else tau
    return ModelMetadata(horizon=net.horizon, num_actuators=net.num_actuators, channels=net.channels,
                         image_size=net.image_size, feature_size=net.feature_size,
                         tau_max=tuple(float(v) for v in tau), rate_hz=float(rate_hz), beta=float(beta),
                         use_depth=net.channels == 4, perception=perception, normalisation=net.normalisation(),
                         datasets=tuple(datasets), metrics=metrics, training=training,
                         predicted_steps=net.predicted_steps, reverse=tuple(bool(r) for r in reverse),
                         zero_offset_rad=tuple(float(v) for v in zero_offset_rad))


def metadata_mismatch(net: DynamicsNet, metadata: ModelMetadata) -> list[str]:
    """Fields where ``metadata`` disagrees with ``net`` (empty when they agree)."""
    problems = [f"{name}: net {getattr(net, name)} != metadata {getattr(metadata, name)}"
                for name in ("horizon", "num_actuators", "channels", "image_size", "feature_size", "predicted_steps")
                if getattr(net, name) != getattr(metadata, name)]
    if net.normalisation() != metadata.normalisation:
        problems.append("normalisation: the metadata's statistics are not the module's")
    if len(metadata.tau_max) != net.num_actuators:
        problems.append(f"tau_max: {len(metadata.tau_max)} values for {net.num_actuators} actuators")
    if metadata.reverse and len(metadata.reverse) != net.num_actuators:
        problems.append(f"reverse: {len(metadata.reverse)} values for {net.num_actuators} actuators")
    if metadata.zero_offset_rad and len(metadata.zero_offset_rad) != net.num_actuators:
        problems.append(f"zero_offset_rad: {len(metadata.zero_offset_rad)} values for {net.num_actuators} actuators")
    return problems


def export_model(net: DynamicsNet, metadata: ModelMetadata, path: str | os.PathLike,
                 verify: bool = True, compiled: torch.jit.ScriptModule | None = None) -> Path:
    """Write ``net`` + ``metadata`` to ``path`` (atomically) and return the path.

    compiled: a scripted DynamicsNet of the same sizes made earlier (``script``); its weights are replaced
    by ``net``'s. TorchScript compiles from the source files on disk, so train() scripts before its long
    loop and exports that: what is exported is the code the net was trained with, even if net.py was
    edited meanwhile. None scripts ``net`` now.
    With ``verify`` the file is loaded back through load_model and must reproduce the eager outputs on a
    random batch (to 1e-5); ValueError otherwise, and nothing is left at ``path``.
    """
    refusal = replace_refusal(path, "model")
    if refusal:
        raise FileExistsError(refusal)
    problems = metadata_mismatch(net, metadata)
    if problems:
        raise ValueError("metadata does not describe this net: " + "; ".join(problems))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if compiled is None:
        scripted = script(net)
    else:
        scripted = compiled
        scripted.load_state_dict(copy.deepcopy(net).cpu().state_dict())
        scripted.eval()
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        with quiet_torchscript():
            torch.jit.save(scripted, temporary, _extra_files={METADATA_FILE: metadata.to_json().encode()})
        if verify:
            _verify(net, temporary)
        os.chmod(temporary, 0o644)  # mkstemp makes it private; a model is read by the daemon's user too
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return path


def export_untrained(path: str | os.PathLike, channels: int = 3, num_actuators: int = 1, horizon: int = 5,
                     tau_max=0.2, seed: int = 0, **metadata) -> Path:
    """Export a freshly initialised DynamicsNet (seeded) to ``path``: for plumbing and timing checks (a
    planning cycle costs the same whatever the weights), never for control quality. ``metadata``: more
    ``make_metadata`` keywords (perception, ...)."""
    from model.net import NetSpec
    torch.manual_seed(seed)
    net = DynamicsNet(NetSpec(channels, num_actuators, horizon)).eval()
    with quiet_torchscript():
        return export_model(net, make_metadata(net, tau_max, **metadata), path)


def _verify(net: DynamicsNet, path: str) -> None:
    loaded = load_model(path).module
    eager = copy.deepcopy(net).cpu().eval()
    generator = torch.Generator().manual_seed(0)
    s, m, t, c = net.image_size, net.num_actuators, net.horizon, net.channels
    image = torch.rand(4, c, s, s, generator=generator)
    joint = torch.randn(4, m, 3, generator=generator)
    torques = (torch.rand(4, t, m, generator=generator) * 2 - 1) * eager.torque_scale
    with torch.no_grad():  # every predicted step (the last is forward's image at t+T)
        expected = eager.decode_steps(eager.encode(image), joint, torques)
        actual = loaded.decode_steps(loaded.encode(image), joint, torques)
    if not torch.allclose(expected, actual, atol=1e-5):
        raise ValueError(f"the exported model disagrees with the eager one by "
                         f"{float((expected - actual).abs().max()):.3g}")
