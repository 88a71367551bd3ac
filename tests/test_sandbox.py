"""Directories the service's sandbox hides or makes read-only (daemon.sandbox), and the refusals that say
so at `record --out` and `load_model`, with the room a recording needs checked before it starts."""
from __future__ import annotations

import errno
import os
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.clock import LockstepClock
from daemon import commands as commands_module
from daemon import recording as recording_module
from daemon import sandbox
from daemon.config import load_config
from daemon.protocol import ErrorCode, LoadModelArgs, ProtocolError
from daemon.loop_values import Mode
from daemon.recording import RecordingFactory
from model.recording_format import RecordLayout, recording_bytes

# /proc/self/mountinfo of a service with PrivateTmp=yes (systemd 249): /tmp and /var/tmp are bind mounts of
# its own directories; /home is ProtectHome=read-only.
SERVICE_MOUNTINFO = """\
24 1 8:1 / / ro,relatime shared:1 - ext4 /dev/sda1 rw
25 24 8:1 /var/lib/dnctl /var/lib/dnctl rw,relatime shared:2 - ext4 /dev/sda1 rw
26 24 8:1 /tmp/systemd-private-5f0c-dnctl.service-AbCd/tmp /tmp rw,relatime shared:3 - ext4 /dev/sda1 rw
27 24 8:1 /var/tmp/systemd-private-5f0c-dnctl@arm2.service-EfGh/tmp /var/tmp rw,relatime shared:4 - ext4 /dev/sda1 rw
28 24 8:2 / /home ro,relatime shared:5 - ext4 /dev/sda2 rw
"""
# The same machine seen from a login shell: /tmp is a tmpfs, nothing private.
SHELL_MOUNTINFO = """\
24 1 8:1 / / rw,relatime shared:1 - ext4 /dev/sda1 rw
26 24 0:30 / /tmp rw,nosuid,nodev shared:3 - tmpfs tmpfs rw
"""
# A daemon run by hand inside another unit with PrivateTmp (a CI runner): its clients share that /tmp.
RUNNER_MOUNTINFO = """\
24 1 8:1 / / rw,relatime shared:1 - ext4 /dev/sda1 rw
26 24 8:1 /tmp/systemd-private-5f0c-gitlab-runner.service-XyZw/tmp /tmp rw,relatime shared:3 - ext4 /dev/sda1 rw
"""


def test_private_tmp_is_read_from_mountinfo():
    assert sandbox.private_temporary_dirs(SERVICE_MOUNTINFO) == ("/tmp", "/var/tmp")
    assert sandbox.private_temporary_dirs(SHELL_MOUNTINFO) == ()
    assert sandbox.private_temporary_dirs(RUNNER_MOUNTINFO) == ()
    private = ("/tmp", "/var/tmp")
    assert sandbox.in_private_tmp(Path("/tmp/runs/a"), private) == "/tmp"
    assert sandbox.in_private_tmp(Path("/var/tmp"), private) == "/var/tmp"
    assert sandbox.in_private_tmp(Path("/tmpfiles/a"), private) is None
    assert sandbox.in_private_tmp(Path("/var/lib/dnctl/runs"), private) is None


def factory(**loop_parts) -> RecordingFactory:
    loop = SimpleNamespace(clock=LockstepClock(), **loop_parts)
    return RecordingFactory(load_config(None, []), loop, "sim")


def test_a_recording_into_the_services_private_tmp_is_refused_saying_why(tmp_path, monkeypatch):
    monkeypatch.setattr(sandbox, "private_temporary_dirs", lambda: (str(tmp_path),))
    with pytest.raises(PermissionError) as refused:
        factory().create(1.0, str(tmp_path / "runs"))
    message = str(refused.value)
    assert f"{tmp_path / 'runs'} is in the daemon's own {tmp_path} (the service runs with PrivateTmp=yes)" in message
    assert "/var/lib/dnctl" in message
    assert not (tmp_path / "runs").exists()  # refused before anything was made


def test_a_read_only_directory_is_refused_with_readwritepaths_not_chmod(tmp_path, monkeypatch):
    real_statvfs = os.statvfs
    monkeypatch.setattr(sandbox.os, "statvfs", lambda path: SimpleNamespace(f_flag=os.ST_RDONLY))
    monkeypatch.setattr(recording_module.os, "access", lambda path, mode: False)
    with pytest.raises(PermissionError) as refused:
        factory().create(1.0, str(tmp_path))
    message = str(refused.value)
    assert refused.value.errno == errno.EROFS and "read-only for the daemon" in message
    assert f"`ReadWritePaths={tmp_path}`" in message and "chmod" not in message
    monkeypatch.setattr(sandbox.os, "statvfs", real_statvfs)  # a writable file system: the chmod advice
    with pytest.raises(PermissionError, match="chmod g\\+rwxs"):
        factory().create(1.0, str(tmp_path))


def test_mkdir_on_a_read_only_file_system_is_refused_like_a_permission(tmp_path, monkeypatch):
    import pathlib

    def read_only(self, *args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    monkeypatch.setattr(pathlib.Path, "mkdir", read_only)
    monkeypatch.setattr(sandbox.os, "statvfs", lambda path: SimpleNamespace(f_flag=os.ST_RDONLY))
    with pytest.raises(PermissionError, match=f"{tmp_path} is on a file system that is read-only"):
        factory().create(1.0, str(tmp_path / "new"))


@pytest.mark.parametrize("spare", [-1, 0])
def test_a_recording_the_disk_has_no_room_for_is_refused_before_it_starts(tmp_path, monkeypatch, spare):
    parts = dict(motors=SimpleNamespace(num_actuators=2), perception=SimpleNamespace(use_depth=False))
    config = load_config(None, [])
    frames = round(0.5 * 60 * config.daemon.rate_hz)
    need = recording_bytes(RecordLayout(2, config.perception.size, False), frames)
    monkeypatch.setattr(recording_module.shutil, "disk_usage", lambda path: SimpleNamespace(free=need + spare))
    started = []

    class Named(Exception):
        """The factory went on to name the recording: the room check let it through."""

    def named(*args):
        started.append(args)
        raise Named

    monkeypatch.setattr(recording_module, "dataset_path", named)
    if spare < 0:
        with pytest.raises(OSError) as refused:
            factory(**parts).create(0.5, str(tmp_path))
        assert refused.value.errno == errno.ENOSPC and not started
        assert f"0.5 minutes take {need / 1e9:.2f} GB ({frames} frames of" in str(refused.value)
        assert need > frames * RecordLayout(2, config.perception.size, False).record_bytes  # and its other files
    else:  # exactly enough: it goes on to name the recording
        with pytest.raises(Named):
            factory(**parts).create(0.5, str(tmp_path))
        assert started


def test_load_model_from_the_services_private_tmp_is_an_io_error(tmp_path, monkeypatch):
    loop = SimpleNamespace(
        mode=Mode.IDLE, clock=LockstepClock(), camera=SimpleNamespace(has_depth=False),
        motors=SimpleNamespace(num_actuators=1, tau_max=np.array([0.2]), actuator_models=("XM430-W350",)))
    commands = commands_module.Commands(loop, load_config(None, []), recordings=None, control_factory=None)
    monkeypatch.setattr(sandbox, "private_temporary_dirs", lambda: (str(tmp_path),))
    with pytest.raises(ProtocolError) as refused:
        commands.load_model(LoadModelArgs(path=str(tmp_path / "rod.pt")))
    assert refused.value.code is ErrorCode.IO_ERROR and "PrivateTmp=yes" in str(refused.value)
