"""The `python -m certgym scene` command: it saves a PNG, and bad input is named."""

from __future__ import annotations

import pytest

from certgym.__main__ import main


def test_scene_command_saves_a_png(tmp_path, capsys):
    out = tmp_path / "x.png"
    rc = main(["scene", *"--env cartpole --size 10 --state 0 0 0 0".split(), "--out", str(out)])
    assert rc == 0
    assert out.is_file() and out.stat().st_size > 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"saved {out}" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "pong", "--state", "0"], "error: unknown environment 'pong'"),
        (
            ["--env", "cartpole", "--state", "0", "0"],
            "error: --state needs 4 numbers ('x', 'x_dot', 'theta', 'theta_dot') for cartpole, "
            "got 2",
        ),
        (["--env", "pendulum", "--size", "7"], "image_size must be at least 8 pixels, got 7"),
        (
            ["--env", "cartpole", "--size", "100000"],
            "image_size must be at most 4096 pixels, got 100000 (one float32 RGB image of that "
            "side alone needs 112 GiB)",
        ),
        (
            ["--env", "pendulum", "--state", "nan", "0"],
            "error: --state must be finite numbers, got theta=nan",
        ),
        (["--env", "cartpole", "--state", "0", "inf", "0", "0"], "got x_dot=inf"),
    ],
)
def test_scene_command_names_bad_input(tmp_path, capsys, args, message):
    out = tmp_path / "x.png"
    rc = main(["scene", *args, "--out", str(out)])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_scene_command_needs_an_env(capsys):
    with pytest.raises(SystemExit) as err:
        main(["scene", "--size", "10"])
    assert err.value.code == 2
    assert "--env" in capsys.readouterr().err


def test_scene_command_writes_to_the_working_directory_by_default(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc = main(["scene", *"--env pendulum --size 10".split()])
    assert rc == 0
    assert (tmp_path / "scene_pendulum_10px.png").is_file()
    assert "saved scene_pendulum_10px.png" in capsys.readouterr().out


def test_scene_command_reports_the_file_it_writes(tmp_path, capsys):
    """An --out without a suffix is saved as a PNG, as matplotlib does: the message names the
    file written (x.png), not the name given."""
    rc = main(["scene", *"--env pendulum --size 8 --out".split(), str(tmp_path / "x")])
    assert rc == 0
    assert (tmp_path / "x.png").is_file() and not (tmp_path / "x").exists()
    assert f"saved {tmp_path / 'x.png'}" in capsys.readouterr().out


def test_scene_command_names_an_out_it_cannot_write(tmp_path, capsys):
    (tmp_path / "file").write_text("")
    out = tmp_path / "file" / "x.png"  # a folder under a file
    rc = main(["scene", *"--env pendulum --size 8 --out".split(), str(out)])
    assert rc == 2
    assert f"error: cannot write --out {out}" in capsys.readouterr().err
