"""DynamicsNet: the paper's layer structure, shapes, normalisation inside the module, gradients to torques."""
import pytest
import torch
from torch import nn

from model.net import DynamicsNet, NetSpec, Normalisation

torch.set_num_threads(1)


def _randomise_batch_norm(net: nn.Module, seed: int = 0) -> None:
    """Give every batch norm non-trivial running statistics (as after training)."""
    generator = torch.Generator().manual_seed(seed)
    for module in net.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.running_mean.normal_(0, 0.5, generator=generator)
            module.running_var.uniform_(0.5, 2.0, generator=generator)


def _inputs(spec: NetSpec, batch: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    s = spec.image_size
    image = torch.rand(batch, spec.channels, s, s, generator=generator)
    joint = torch.randn(batch, spec.num_actuators, 3, generator=generator)
    torques = torch.rand(batch, spec.horizon, spec.num_actuators, generator=generator) * 0.4 - 0.2
    return image, joint, torques


@pytest.mark.parametrize("channels,actuators,horizon", [(3, 1, 10), (4, 2, 5), (3, 2, 15)])
def test_shapes_and_range(channels, actuators, horizon):
    spec = NetSpec(channels, actuators, horizon)
    net = DynamicsNet(spec).eval()
    image, joint, torques = _inputs(spec, 5)
    with torch.no_grad():
        features = net.encode(image)
        out = net.decode(features, joint, torques)
        assert torch.equal(out, net(image, joint, torques))
    assert features.shape == (5, 128)
    assert out.shape == (5, 64, 64)
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0


def test_layer_structure_is_the_papers():
    spec = NetSpec(3, 2, 10)
    net = DynamicsNet(spec)
    convs = [m for m in net.conv.modules() if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [4, 8, 16, 32, 64]
    assert all(c.kernel_size == (3, 3) and c.stride == (2, 2) and c.padding == (1, 1) for c in convs)
    assert convs[0].in_channels == 3
    linears = [m for m in net.fc.modules() if isinstance(m, nn.Linear)]
    assert [linears[0].in_features] + [lin.out_features for lin in linears] == [128 + 2 * (3 + 10), 128, 128,
                                                                                 128, 256]
    deconvs = [m for m in net.deconv.modules() if isinstance(m, nn.ConvTranspose2d)] + [net.output]
    assert [d.out_channels for d in deconvs] == [32, 16, 8, 4, 1]
    assert all(d.kernel_size == (3, 3) and d.stride == (2, 2) for d in deconvs)
    # batch norm after every layer but the output: 5 conv + 1 feature + 4 fc + 4 deconv
    assert sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules()) == 14


def test_broadcasts_one_state_over_candidates():
    spec = NetSpec(3, 1, 10)
    net = DynamicsNet(spec).eval()
    _randomise_batch_norm(net)
    image, joint, torques = _inputs(spec, 6)
    features = net.encode(image[:1])
    broadcast = net.decode(features, joint[:1], torques)
    repeated = net.decode(features.expand(6, -1), joint[:1].expand(6, -1, -1), torques)
    assert torch.allclose(broadcast, repeated, atol=1e-6)


def test_normalisation_is_applied_to_raw_inputs():
    spec = NetSpec(3, 1, 4)
    normalisation = Normalisation(image_mean=(0.1, 0.0, 0.5), image_std=(0.3, 2.0, 4.0),
                                  joint_mean=((0.5, -1.0, 0.02),), joint_std=((2.0, 3.0, 0.1),),
                                  torque_scale=(0.2,))
    torch.manual_seed(0)
    raw = DynamicsNet(spec, normalisation).eval()
    plain = DynamicsNet(spec).eval()
    plain.load_state_dict({k: v for k, v in raw.state_dict().items()
                           if k not in ("image_mean", "image_std", "joint_mean", "joint_std", "torque_scale")},
                          strict=False)
    image, joint, torques = _inputs(spec, 3)
    mean = torch.tensor(normalisation.image_mean).view(1, -1, 1, 1)
    std = torch.tensor(normalisation.image_std).view(1, -1, 1, 1)
    normalised = plain((image - mean) / std, (joint - torch.tensor(normalisation.joint_mean))
                       / torch.tensor(normalisation.joint_std), torques / 0.2)
    assert torch.allclose(raw(image, joint, torques), normalised, atol=1e-6)
    read_back = raw.normalisation()
    assert read_back.image_std == pytest.approx(normalisation.image_std)
    assert read_back.joint_mean[0] == pytest.approx(normalisation.joint_mean[0])
    assert read_back.torque_scale == pytest.approx((0.2,))


def test_bad_normalisation_is_refused():
    spec = NetSpec(3, 1, 4)
    bad = Normalisation.identity(spec)
    with pytest.raises(ValueError, match="image_std"):
        DynamicsNet(spec, Normalisation(bad.image_mean, (1.0, 0.0, 1.0), bad.joint_mean, bad.joint_std,
                                        bad.torque_scale))
    with pytest.raises(ValueError, match="joint_mean"):
        DynamicsNet(spec, Normalisation(bad.image_mean, bad.image_std, ((0.0, 0.0, 0.0),) * 2, bad.joint_std,
                                        bad.torque_scale))


def test_gradient_reaches_the_torques_without_the_conv_block():
    spec = NetSpec(3, 1, 10)
    net = DynamicsNet(spec).eval()
    _randomise_batch_norm(net)
    image, joint, torques = _inputs(spec, 4)
    with torch.no_grad():
        features = net.encode(image[:1])
    torques.requires_grad_(True)
    net.decode(features, joint[:1], torques).mean().backward()
    assert torques.grad is not None and float(torques.grad.abs().sum()) > 0
    assert all(p.grad is None for p in net.conv.parameters())


@pytest.mark.parametrize("call,message", [
    (lambda net, i, j, t: net.encode(i[:, :2]), "image: expected"),
    (lambda net, i, j, t: net.decode(net.encode(i), j[:, :, :2], t), "joint: expected"),
    (lambda net, i, j, t: net.decode(net.encode(i), j, t[:, :3]), "torques: expected"),
])
def test_wrong_shapes_are_named(call, message):
    spec = NetSpec(3, 1, 5)
    net = DynamicsNet(spec).eval()
    with pytest.raises(ValueError, match=message):
        call(net, *_inputs(spec, 2))


def test_spec_validation():
    with pytest.raises(ValueError, match="channels"):
        NetSpec(2, 1, 10)
    with pytest.raises(ValueError, match="image_size"):
        NetSpec(3, 1, 10, image_size=48)
    with pytest.raises(ValueError, match="horizon"):
        NetSpec(3, 1, 0)


def test_joint_position_is_taken_modulo_one_turn():
    spec = NetSpec(3, 1, 5)
    net = DynamicsNet(spec).eval()
    _randomise_batch_norm(net)
    image, joint, torques = _inputs(spec, 3)
    turned = joint.clone()
    turned[:, :, 0] += 2 * torch.pi * torch.tensor([1.0, -3.0, 17.0]).view(3, 1)
    with torch.no_grad():
        out = net(image, joint, torques)
        turned_error = float((net(image, turned, torques) - out).abs().max())
        shifted_change = float((net(image, joint + 0.5, torques) - out).abs().max())
    assert turned_error < 1e-4 and shifted_change > 10 * turned_error
