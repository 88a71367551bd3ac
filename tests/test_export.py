"""Export and loading: TorchScript with metadata inside, eager/scripted agreement (outputs and gradients),
a fresh process with plain torch.jit.load, refusal of a model for other hardware, clear load errors."""
import copy
import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import zipfile

import pytest
import torch
from torch import nn

from model.export import export_model, export_untrained, make_metadata, script
from model.loading import (DatasetIdentity, HardwareSpec, ModelLoadError, ModelMetadata, ModelMismatchError,
                           ValidationMetrics, load_model, read_metadata, weights_sha256)
from model.net import DynamicsNet, NetSpec, Normalisation

torch.set_num_threads(1)


def _trained_looking_net(spec: NetSpec, seed: int = 0) -> DynamicsNet:
    torch.manual_seed(seed)
    m = spec.num_actuators
    normalisation = Normalisation(image_mean=(0.1,) + (0.0,) * (spec.channels - 1),
                                  image_std=(0.3,) + (1.5,) * (spec.channels - 1),
                                  joint_mean=((0.2, 0.0, 0.01),) * m, joint_std=((1.0, 2.0, 0.1),) * m,
                                  torque_scale=(0.2,) * m)
    net = DynamicsNet(spec, normalisation)
    for module in net.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.running_mean.normal_(0, 0.3)
            module.running_var.uniform_(0.5, 2.0)
    return net.eval()


def _inputs(spec: NetSpec, batch: int, seed: int = 1):
    generator = torch.Generator().manual_seed(seed)
    s = spec.image_size
    image = (torch.rand(batch, spec.channels, s, s, generator=generator) > 0.8).float()
    joint = torch.randn(batch, spec.num_actuators, 3, generator=generator)
    torques = torch.rand(batch, spec.horizon, spec.num_actuators, generator=generator) * 0.4 - 0.2
    return image, joint, torques


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    spec = NetSpec(3, 1, 10)
    net = _trained_looking_net(spec)
    metadata = make_metadata(net, 0.2, datasets=(DatasetIdentity("/data/rod", "ab" * 32, 10800, "rod"),),
                             metrics=ValidationMetrics(samples=100, loss=0.01, chamfer=50.0, copy_chamfer=120.0,
                                                       mean_chamfer=200.0, held_out_set="test"),
                             reverse=(False,))
    path = export_model(net, metadata, tmp_path_factory.mktemp("model") / "rod_T10.pt")
    return net, metadata, path


def test_metadata_travels_inside_the_file(exported):
    net, metadata, path = exported
    assert read_metadata(path) == metadata
    loaded = load_model(path)
    assert loaded.metadata.horizon == 10 and loaded.metadata.tau_max == (0.2,)
    assert loaded.metadata.datasets[0].frames == 10800
    assert loaded.module.horizon == 10 and loaded.module.num_actuators == 1
    with zipfile.ZipFile(path) as archive:  # a TorchScript archive with our JSON as an extra file
        name = next(n for n in archive.namelist() if n.endswith("extra/dnctl/metadata.json"))
        assert json.loads(archive.read(name))["horizon"] == 10


def test_the_weights_digest_follows_the_weights_and_not_the_file(exported, tmp_path):
    net, metadata, path = exported
    # the same weights exported again, under another name, with other metadata: another file, the same digest
    other_metadata = dataclasses.replace(metadata, datasets=(DatasetIdentity("/data/x", "cd" * 32, 5, "rod"),))
    again = export_model(net, other_metadata, tmp_path / "copy.pt")
    assert again.read_bytes() != path.read_bytes()
    assert weights_sha256(again) == weights_sha256(path)
    changed = copy.deepcopy(net)
    with torch.no_grad():
        next(changed.parameters()).view(-1)[0] += 1e-6  # one weight, a little
    assert weights_sha256(export_model(changed, metadata, tmp_path / "changed.pt")) != weights_sha256(path)


def test_metrics_of_a_model_from_before_the_test_set_read_as_selection_set_figures(exported):
    _, metadata, _ = exported
    assert read_metadata(exported[2]).metrics.held_out_set == "test"
    table = json.loads(metadata.to_json())
    del table["metrics"]["held_out_set"]  # as older dnctl wrote it: figures on the epoch-choosing chunks
    assert ModelMetadata.from_json(json.dumps(table)).metrics.held_out_set == "selection"


def test_a_model_that_does_not_say_its_motors_direction_fits_either(exported, tmp_path):
    net, metadata, path = exported
    assert read_metadata(path).reverse == (False,)
    table = json.loads(metadata.to_json())
    del table["reverse"]  # as dnctl wrote it before it kept the direction
    older = ModelMetadata.from_json(json.dumps(table))
    assert older.reverse == ()
    older_path = export_model(net, older, tmp_path / "older.pt")
    for reverse in ((True,), (False,), ()):
        load_model(older_path, expect=HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), reverse=reverse))
    with pytest.raises(ModelLoadError, match="reverse"):
        ModelMetadata.from_json(json.dumps({**table, "reverse": ["yes"]}))


def test_a_model_keeps_its_motors_zeros_and_a_sim_model_on_hardware_is_refused_for_its_source(tmp_path):
    sim = export_untrained(tmp_path / "rod.pt", zero_offset_rad=(0.0,), reverse=(False,),
                           datasets=(DatasetIdentity("/data/rod", "ab" * 32, 10, "rod"),))
    assert read_metadata(sim).zero_offset_rad == (0.0,)
    rig = HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), source="hardware", reverse=(True,),
                       zero_offset_rad=(-3.1416,))
    with pytest.raises(ModelMismatchError, match="recordings of source = rod, the hardware has hardware"):
        load_model(sim, expect=rig)  # for what it is, not for its motors' settings
    load_model(sim, expect=dataclasses.replace(rig, source="", reverse=(False,)))  # zeros are not refused here
    assert read_metadata(export_untrained(tmp_path / "unsaid.pt")).zero_offset_rad == ()
    with pytest.raises(ValueError, match="zero_offset_rad: expected 1 values"):
        HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), zero_offset_rad=(0.0, 0.0))


@pytest.mark.parametrize("spec", [NetSpec(3, 1, 10), NetSpec(4, 2, 5)])
def test_eager_and_scripted_agree_in_outputs_and_torque_gradients(spec):
    net = _trained_looking_net(spec, seed=3)
    scripted = script(net)
    image, joint, torques = _inputs(spec, 6)
    target = torch.rand(6, spec.image_size, spec.image_size)
    gradients, outputs = [], []
    for module in (net, scripted):
        with torch.no_grad():
            features = module.encode(image)
        sequence = torques.clone().requires_grad_(True)
        out = module.decode(features, joint, sequence)
        ((out - target) ** 2).mean().backward()
        outputs.append(out.detach())
        gradients.append(sequence.grad)
    assert torch.allclose(outputs[0], outputs[1], atol=1e-6)
    assert float(gradients[0].abs().max()) > 0
    assert torch.allclose(gradients[0], gradients[1], rtol=1e-4, atol=1e-9)


def test_fresh_process_plain_torch_jit_load_reproduces_eager(exported, tmp_path):
    net, _, path = exported
    spec = net.spec
    image, joint, torques = _inputs(spec, 3)
    with torch.no_grad():
        expected = net(image, joint, torques)
    torch.save({"image": image, "joint": joint, "torques": torques, "expected": expected}, tmp_path / "io.pt")
    code = textwrap.dedent(f"""
        import torch
        torch.set_num_threads(1)
        io = torch.load({str(tmp_path / 'io.pt')!r})
        module = torch.jit.load({str(path)!r})
        with torch.no_grad():
            out = module(io["image"], io["joint"], io["torques"])
            decoded = module.decode(module.encode(io["image"]), io["joint"], io["torques"])
        print(float((out - io["expected"]).abs().max()), float((decoded - out).abs().max()))
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    forward_error, decode_error = map(float, result.stdout.split())
    assert forward_error < 1e-5 and decode_error < 1e-6


def test_loading_survives_warnings_as_errors(exported):
    _, _, path = exported
    code = f"from model.loading import load_model; print(load_model({str(path)!r}).metadata.horizon)"
    result = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "10"


@pytest.mark.parametrize("expect,field,values", [
    (HardwareSpec(num_actuators=2, channels=3, tau_max=(0.2, 0.2)), "M", ("1", "2")),
    (HardwareSpec(num_actuators=1, channels=4, tau_max=(0.2,)), "channels", ("3", "4")),
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.3,)), "tau_max", ("0.2", "0.3")),
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), image_size=128), "image_size", ("64", "128")),
    # the string has the rod's M, channels and tau_max: only the recordings tell them apart
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), source="string"), "source", ("rod", "string")),
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), source="hardware"), "source", ("rod", "hardware")),
    # T frames ahead, the velocity and the flow are the training rate's: a 30 Hz model means nothing at 15 Hz
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), rate_hz=15.0), "rate_hz", ("30.0", "15.0")),
    # trained with the motor turning one way, its torques would push the other way
    (HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), reverse=(True,)), "reverse", ("[false]", "[true]")),
])
def test_model_for_other_hardware_is_refused_naming_both_values(exported, expect, field, values):
    _, _, path = exported
    with pytest.raises(ModelMismatchError) as caught:
        load_model(path, expect=expect)
    message = str(caught.value)
    assert caught.value.field == field
    assert field in message and str(path) in message
    assert all(value in message for value in values)


def test_matching_hardware_is_accepted(exported):
    _, _, path = exported
    loaded = load_model(path, expect=HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2000001,),
                                                  image_size=64, source="rod", rate_hz=30.00001, reverse=(False,)))
    assert loaded.path == str(path)
    for unchecked in ("", "fake"):  # no source, or the in-memory test devices
        load_model(path, expect=HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,), source=unchecked))


def test_unloadable_files_give_clear_errors(tmp_path):
    with pytest.raises(ModelLoadError, match="not found"):
        load_model(tmp_path / "missing.pt")
    with pytest.raises(ModelLoadError, match="is not a model file: a directory"):
        load_model(tmp_path)
    with pytest.raises(ModelLoadError, match="is not a model file: not a regular file"):
        load_model("/dev/null")
    with pytest.raises(ModelLoadError, match=r"^/a{199}\.\.\. \(4096 characters\) cannot be read: File name too long$"):
        load_model("/" + "a" * 4095)  # stat fails with ENAMETOOLONG: an OSError, not "not found"
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"this is not a model")
    with pytest.raises(ModelLoadError, match=r"not a TorchScript model: not a zip archive \(it starts with b'this'\)"):
        load_model(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.jit.save(torch.jit.script(nn.Linear(2, 2)), str(foreign))
    with pytest.raises(ModelLoadError, match="not a dnctl model"):
        load_model(foreign)


def test_a_model_damaged_inside_its_weights_is_refused(exported, tmp_path):
    """Zeroed bytes in a weight tensor: torch loads such a file (its CRCs unchecked), and a finite output
    on a zero input passes; the archive's own CRC names the entry."""
    _, _, path = exported
    with zipfile.ZipFile(path) as archive:
        entry = next(i for i in archive.infolist() if "/data/" in i.filename and i.file_size > 1000)
    raw = bytearray(path.read_bytes())
    start = entry.header_offset + 30 + len(entry.filename.encode()) + len(entry.extra)  # past the local header
    raw[start:start + entry.file_size] = bytes(entry.file_size)
    damaged = tmp_path / "damaged.pt"
    damaged.write_bytes(bytes(raw))
    with pytest.raises(ModelLoadError, match=rf"damaged\.pt is damaged: {entry.filename} inside it fails its CRC"):
        load_model(damaged)
    odd = bytearray(path.read_bytes())
    central = odd.index(b"PK\x01\x02")  # the first entry's central directory record: its compression method
    odd[central + 10:central + 12] = (99).to_bytes(2, "little")  # one zipfile cannot read (NotImplementedError)
    unsupported = tmp_path / "unsupported.pt"
    unsupported.write_bytes(bytes(odd))
    with pytest.raises(ModelLoadError, match=r"unsupported\.pt is not a TorchScript model: its zip archive is "
                                             r"incomplete or damaged"):
        load_model(unsupported)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:100_000])
    with pytest.raises(ModelLoadError, match=r"truncated\.pt is not a TorchScript model: its zip archive is "
                                             r"incomplete or damaged"):
        load_model(truncated)


def test_an_export_never_replaces_what_is_not_an_earlier_model(exported, tmp_path):
    net, metadata, path = exported
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)  # like /dev/null: os.replace would swap the node for a file
    with pytest.raises(FileExistsError, match="pipe exists and is not a regular file"):
        export_model(net, metadata, pipe)
    notes = tmp_path / "notes.json"
    notes.write_text("{}")
    with pytest.raises(FileExistsError, match="notes.json exists and is not a dnctl model"):
        export_model(net, metadata, notes)
    assert pipe.is_fifo() and notes.read_text() == "{}"
    again = tmp_path / "again.pt"
    again.write_bytes(path.read_bytes())
    assert export_model(net, metadata, again) == again  # an earlier model is replaced, as a retrain does


def test_bad_metadata_is_named():
    with pytest.raises(ModelLoadError, match="not valid JSON"):
        ModelMetadata.from_json("{")
    with pytest.raises(ModelLoadError, match="not a dnctl model"):
        ModelMetadata.from_json('{"format": "other"}')
    with pytest.raises(ModelLoadError, match="missing the field"):
        ModelMetadata.from_json('{"format": "dnctl-dynamics-net", "version": 1}')


def test_export_refuses_metadata_of_another_net(tmp_path):
    net = _trained_looking_net(NetSpec(3, 1, 10))
    other = _trained_looking_net(NetSpec(3, 1, 5))
    with pytest.raises(ValueError, match="horizon"):
        export_model(net, make_metadata(other, 0.2), tmp_path / "m.pt")
    assert list(tmp_path.iterdir()) == []


def _saved_bypassing_export(net, metadata, path):
    """``net`` saved with ``metadata`` as export_model would, but without its checks (a hand-edited file or
    an export bug): what load_model's own check of the module against its metadata must catch."""
    from model.loading import METADATA_FILE
    torch.jit.save(script(net), str(path), _extra_files={METADATA_FILE: metadata.to_json().encode()})
    return path


def test_a_file_whose_metadata_misstates_its_module_is_refused(tmp_path):
    # the hardware check reads the metadata: a metadata that lies about the module must not pass it
    two = _trained_looking_net(NetSpec(3, 2, 10))
    one = _trained_looking_net(NetSpec(3, 1, 10))
    path = _saved_bypassing_export(two, make_metadata(one, 0.2), tmp_path / "m.pt")
    with pytest.raises(ModelLoadError, match=r"module num_actuators = 2 disagrees with its metadata \(1\)"):
        load_model(path, expect=HardwareSpec(num_actuators=1, channels=3, tau_max=(0.2,)))


def test_a_model_with_a_non_finite_weight_is_refused_at_load(tmp_path):
    net = _trained_looking_net(NetSpec(3, 1, 10))
    with torch.no_grad():
        next(net.parameters()).view(-1)[0] = float("nan")
    path = _saved_bypassing_export(net, make_metadata(net, 0.2), tmp_path / "m.pt")
    with pytest.raises(ModelLoadError, match="non-finite or mis-shaped output on a zero input"):
        load_model(path)


def test_export_of_a_net_scripted_before_training_carries_the_trained_weights(tmp_path):
    spec = NetSpec(3, 1, 10)
    before = _trained_looking_net(spec, seed=1)
    compiled = script(before)          # as train() does before its loop
    after = _trained_looking_net(spec, seed=2)  # "trained": other weights, same sizes
    path = export_model(after, make_metadata(after, 0.2), tmp_path / "m.pt", compiled=compiled)
    image, joint, torques = _inputs(spec, 2)
    with torch.no_grad():
        assert torch.allclose(load_model(path).module(image, joint, torques), after(image, joint, torques),
                              atol=1e-5)
