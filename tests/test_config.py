import pytest

from daemon.config import Config, load_config
from drivers.errors import ConfigError, UnknownKeyError


def test_embedded_default_is_the_simulated_rod():
    config = load_config(None, [])
    assert isinstance(config, Config)
    assert (config.camera.type, config.motors.type, config.sim.scene) == ("sim", "sim", "rod")


def test_dotted_overrides_are_typed():
    config = load_config(None, ["sim.scene=string", "motors.ids=[1, 2]", "daemon.rate_hz=60"])
    assert config.sim.scene == "string"
    assert config.motors.ids == (1, 2)
    assert config.daemon.rate_hz == 60.0


def test_file_then_overrides(tmp_path, monkeypatch):
    path = tmp_path / "dnctl.toml"
    path.write_text('[sim]\nscene = "cloth"\nseed = 4\n')
    monkeypatch.setenv("DNCTL_CONFIG", str(path))
    config = load_config(None, ["sim.seed=5"])
    assert (config.sim.scene, config.sim.seed) == ("cloth", 5)


@pytest.mark.parametrize("override, key", [
    ("motors.tau_max=-1", "motors.tau_max"),
    ("sim.scene=banana", "sim.scene"),
    ("sim.bogus=1", "sim.bogus"),
    ("daemon.rate_hz=\"fast\"", "daemon.rate_hz"),
    ("motors.ids=[1, 1]", "motors.ids"),
    ("motors.baudrate=1000001", "motors.baudrate"),  # not a rate of the Baud Rate item: connect would fail
    ("motors.max_consecutive_errors=50", "motors.max_consecutive_errors"),  # blind for 1.7 s at 30 Hz
    ("camera.depth=3", "camera.depth"),
    ("record.dtau_max=nan", "record.dtau_max"),
    (["camera.type=\"realsense\"", "camera.fps=90"], "camera.fps"),  # the D435's colour stops at 60
    # across sections: what used to load and then fail at start, or in the first cycle
    ("camera.type=bogus", "camera.type"),
    (["motors.type=bogus", "sim.clock=lockstep"], "motors.type"),  # the name first, then the clock's needs
    (["camera.width=320", "camera.height=240"], "perception.roi"),
])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ConfigError) as caught:
        load_config(None, override if isinstance(override, list) else [override])
    assert caught.value.key == key
    assert key in str(caught.value)


def test_an_unknown_key_is_its_own_error_and_a_bad_value_is_not():
    with pytest.raises(UnknownKeyError, match=r"^motors\.tau_mx: unknown key"):  # placed under its section
        load_config(None, ["motors.tau_mx=0.1"])
    with pytest.raises(ConfigError) as bad_value:
        load_config(None, ["motors.tau_max=-1"])
    assert not isinstance(bad_value.value, UnknownKeyError)


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.toml", [])
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, [])


def test_a_bad_key_or_value_from_the_config_file_names_the_file(tmp_path):
    config = tmp_path / "dnctl.toml"
    config.write_text('[sim]\nscnee = "string"\n')
    with pytest.raises(UnknownKeyError, match=rf"^sim.scnee: unknown key .*\(set in {config}\)$"):
        load_config(config, [])
    config.write_text("[daemon]\nstale_command_s = 0\n")
    with pytest.raises(ConfigError, match=rf"^daemon.stale_command_s: .*\(set in {config}\)$"):
        load_config(config, [])
    with pytest.raises(ConfigError) as overridden:  # a --set that gives the bad value is no fault of the file
        load_config(config, ["daemon.stale_command_s=-1"])
    assert str(config) not in str(overridden.value)
    config.write_text('[sim]\nscene = "rod"\n')
    with pytest.raises(ConfigError) as whole_table:  # nor one given by a --set of its whole table
        load_config(config, ['sim={scene="nosuch"}'])
    assert whole_table.value.key == "sim.scene" and str(config) not in str(whole_table.value)
    config.write_text("[perception]\nroi = [0, 0, \"a\", 0]\n")
    with pytest.raises(ConfigError, match=rf"\(set in {config}\)$"):  # an element of a list the file set
        load_config(config, [])
    config.write_text("[camera]\nwidth = 320\n")
    with pytest.raises(ConfigError) as default:  # nor a check of a key the file leaves unset
        load_config(config, ["camera.height=240"])
    assert default.value.key == "perception.roi" and "(in " not in str(default.value)


def test_a_bus_watchdog_shorter_than_two_control_periods_is_refused_on_hardware():
    hardware = ["motors.type=dynamixel", "motors.model=XM430-W350"]
    with pytest.raises(ConfigError, match="shorter than two control periods") as error:
        load_config(None, [*hardware, "motors.watchdog_ms=40"])  # 30 Hz: 67 ms
    assert error.value.key == "motors.watchdog_ms"
    assert load_config(None, [*hardware, "motors.watchdog_ms=80"]).motors.watchdog_ms == 80
    assert load_config(None, [*hardware, "motors.watchdog_ms=40", "daemon.rate_hz=100"]).motors.watchdog_ms == 40
    assert load_config(None, [*hardware, "motors.watchdog_ms=0"]).motors.watchdog_ms == 0  # off: warned at connect


@pytest.mark.parametrize("override", ["motors.tau_max=inf", "motors.torque_offset=[nan]",
                                      "motors.torque_constant=[inf]"])
def test_non_finite_motor_calibration_is_refused(override):
    with pytest.raises(ConfigError, match="finite"):
        load_config(None, [override])


def test_load_config_with_sections_reads_and_checks_only_those(tmp_path):
    path = tmp_path / "dnctl.toml"
    path.write_text('[motors]\nids = [4, 5]\n\n[daemon]\nruntime_dir = "/tmp/elsewhere"\nwatchdog_stall_s = "x"\n\n'
                    '[planner]\nunknown_key = 1\n')
    with pytest.raises(ConfigError):
        load_config(path)
    config = load_config(path, ["camera.fps=15"], sections=("motors", "daemon.runtime_dir"))
    assert config.motors.ids == (4, 5) and config.daemon.runtime_dir == "/tmp/elsewhere"
    assert config.daemon.watchdog_stall_s == Config().daemon.watchdog_stall_s  # the rest keep their defaults
    assert config.camera.fps == Config().camera.fps
    with pytest.raises(ConfigError, match="motors"):
        load_config(path, ["motors.ids=oops"], sections=("motors",))  # what is read is still checked


def test_a_roi_inside_the_frame_and_a_small_offset_load():
    config = load_config(None, ["camera.width=320", "camera.height=240", "perception.roi=[40, 0, 240, 240]",
                                "motors.torque_offset=[0.01]"])
    assert config.perception.roi == (40, 0, 240, 240) and config.motors.torque_offset == (0.01,)
    assert load_config(None, ["camera.width=320", "camera.height=240", "perception.roi=[0, 0, 0, 0]"])


def test_the_torque_off_sections_load_whatever_the_calibration_says():
    from tools.cmd_daemon import TORQUE_OFF_SECTIONS
    # an offset the daemon refuses at start (above tau_max) must not keep `dnctl torque-off` from running
    config = load_config(None, ["motors.torque_offset=[0.5]", "camera.type=bogus"], sections=TORQUE_OFF_SECTIONS)
    assert config.motors.torque_offset == (0.5,)


def test_torch_worker_threads_are_refused_with_sched_fifo():
    # The control thread would create torch's OpenMP workers, and they would inherit its SCHED_FIFO.
    with pytest.raises(ConfigError, match="torch's worker threads would inherit SCHED_FIFO") as error:
        load_config(None, ["daemon.sched_fifo_priority=20", "daemon.torch_threads=2"])
    assert error.value.key == "daemon.torch_threads"
    assert load_config(None, ["daemon.sched_fifo_priority=20"]).daemon.torch_threads == 1
    assert load_config(None, ["daemon.torch_threads=2"]).daemon.torch_threads == 2  # no FIFO: any count


def test_a_manual_exposure_longer_than_a_frame_is_refused():
    with pytest.raises(ConfigError, match="at most one frame period .33333 us at 30 fps."):
        load_config(None, ["camera.type=realsense", "camera.exposure_us=40000"])
    assert load_config(None, ["camera.type=realsense", "camera.exposure_us=30000"]).camera.exposure_us == 30000


def test_perception_from_a_json_table_and_its_differences():
    from model.config import PerceptionConfig, perception_differences, perception_from_table

    stored = perception_from_table({"roi": [0, 0, 640, 480], "threshold": 90, "from_a_newer_dnctl": 1})
    assert stored == PerceptionConfig(roi=(0, 0, 640, 480), threshold=90)  # lists are tuples, unknown keys go
    assert perception_differences(stored, PerceptionConfig()) == ["roi", "threshold"]  # in field order
    assert perception_differences(stored, stored) == []
    with pytest.raises(ValueError, match="size"):
        perception_from_table({"size": 50})
