import json

import pytest

from tools import cli
from training.sim.driver import DriverParams
from training.sim.episode import run_episodes
from training.sim.scenario import sudden_obstacle


def test_episode_command_writes_png_and_json_matching_a_direct_run(tmp_path):
    out = tmp_path / "run" / "ep.png"
    rc = cli.main(["episode", "--cai", "0.3", "--t-m", "0.75", "--mu", "0.9", "--size", "7x5",
                   "--driver", "sigma_rad=0.002", "--seed", "3", "--out", str(out)])  # fmt: skip
    assert rc == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    report = json.loads(out.with_suffix(".json").read_text())
    direct = run_episodes(sudden_obstacle("7x5", mu=0.9), DriverParams(t_m_s=0.75, sigma_rad=0.002), 0.3, seed=3)
    assert report["outcome"] == direct.outcome.summary(0)
    assert report["driver"]["t_m_s"] == 0.75 and report["scenario"]["obstacle_a_m"] == 7.0


@pytest.mark.parametrize(
    "argv, message",
    [(["--driver", "t_m_s=-1"], "t_m_s"), (["--driver", "bogus"], "NAME=VALUE"), (["--cai", "2"], "cai"),
     (["--scenario", "lead_braking", "--size", "8x5"], "--size")],
)  # fmt: skip
def test_bad_arguments_fail_with_a_message(tmp_path, capsys, argv, message):
    assert cli.main(["episode", *argv, "--out", str(tmp_path / "x.png")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
