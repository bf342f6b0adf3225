"""wavelet_jax.cli: the command-line value parsers every script shares."""

import argparse

import pytest

from wavelet_jax.cli import ArgumentValueError, hw_list_type, hw_type, parse_hw, parse_hw_list, parse_pairs, parse_value


def test_parse_hw():
    assert parse_hw("480x640") == (480, 640)
    assert parse_hw(" 96X128 ") == (96, 128)
    for bad in ("480", "480x", "axb", "1x2x3", ""):
        with pytest.raises(ValueError, match=f"--image {bad!r}: expected HxW"):
            parse_hw(bad, "--image")
    with pytest.raises(ValueError, match=r"'0x10': height and width must be at least 1"):
        parse_hw("0x10")
    with pytest.raises(ValueError, match="at least 32"):
        parse_hw("16x640", minimum=32)
    assert parse_hw("32x32", minimum=32) == (32, 32)


def test_parse_hw_list():
    assert parse_hw_list("120x160,480x640") == [(120, 160), (480, 640)]
    with pytest.raises(ValueError, match="--res '120x'"):
        parse_hw_list("480x640,120x", "--res")


def test_argparse_prints_the_message(capsys):
    p = argparse.ArgumentParser()
    p.add_argument("--image", type=hw_type(), default="240x320")
    p.add_argument("--res", type=hw_list_type(minimum=32), default="120x160")
    assert p.parse_args([]).image == (240, 320)  # string defaults go through the parser too
    assert p.parse_args(["--res", "32x32,64x64"]).res == [(32, 32), (64, 64)]
    with pytest.raises(SystemExit):
        p.parse_args(["--image", "240"])
    assert "argument --image: '240': expected HxW, e.g. 480x640" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        p.parse_args(["--res", "32x32,16x64"])
    assert "argument --res: '16x64': height and width must be at least 32" in capsys.readouterr().err
    assert issubclass(ArgumentValueError, ValueError)


def test_parse_value():
    assert parse_value("true") is True and parse_value("False") is False
    assert parse_value("3") == 3 and isinstance(parse_value("3"), int)
    assert parse_value("0.5") == 0.5
    assert parse_value("resnet18") == "resnet18"


def test_parse_pairs():
    assert parse_pairs(["a=1", "b=x=y", "a=2"], "--set") == {"a": "2", "b": "x=y"}
    assert parse_pairs([], "--set") == {}
    for bad in ("a", "=1"):
        with pytest.raises(ValueError, match=f"--set {bad!r}: expected KEY=VALUE"):
            parse_pairs([bad], "--set")
