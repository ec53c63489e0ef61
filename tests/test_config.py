import pytest

from monitor import config
from monitor.errors import ConfigError


def test_defaults_validate():
    cfg = config.load(None)
    assert cfg.service.mavlink == ("udpin://0.0.0.0:14550",) and not cfg.service.active
    assert cfg.pipeline.horizons_s[0] == 0.5 and cfg.pipeline.horizons_s[-1] == 10.0


def test_deploy_example_loads():
    from pathlib import Path

    cfg = config.load(str(Path(__file__).resolve().parents[1] / "deploy" / "uavmon.toml"))
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)


def test_the_fleet_factor_is_on_by_default_and_can_be_turned_off():
    from monitor.pipeline import fleet_factor

    assert fleet_factor(config.load(None)) is not None
    assert fleet_factor(config.replace(config.load(None), pipeline={"fleet_factor": False})) is None


@pytest.mark.parametrize("text,needle", [
    ("[service\nactive = 1", "not valid TOML"),
    ("[service]\nactive = 1", "service.active: expected true or false"),
    ("[service]\nbogus = 1", "unknown key 'bogus'"),
    ("[zenoh]\nmode = 'mesh'", "zenoh.mode"),
    ("[service]\nloop_cpus = [4096]", "service.loop_cpus: CPU 4096 is not one this process may use"),
    ("[service]\nhelper_cpus = [0]", "service.helper_cpus needs service.loop_cpus"),
    ("[pipeline]\nhorizons_s = [3, 1]", "horizons_s"),
    ("[service]\nallow_system_ids = [300]", "not a MAVLink system id"),
    ("[nope]\nx = 1", "unknown key 'nope'"),
], ids=["toml-syntax", "wrong-type", "unknown-key", "bad-mode", "loop-cpu", "helpers-alone", "horizons-order", "sysid-range",
        "unknown-section"])
def test_bad_config_is_one_clear_line(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        config.load(str(path))
    assert needle in str(e.value) and "\n" not in str(e.value) and str(path) in str(e.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        config.load(str(tmp_path / "absent.toml"))
