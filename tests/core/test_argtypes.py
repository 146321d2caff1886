"""The shared argparse type parsers: what they accept and the message of what they refuse."""

import argparse

import pytest

from larpose.argtypes import fraction, integer_at_least, positive_float, unit_interval


def test_integer_at_least():
    assert integer_at_least(0)("0") == 0 and integer_at_least(1)("7") == 7
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer >= 1, got 0"):
        integer_at_least(1)("0")
    with pytest.raises(argparse.ArgumentTypeError, match="expected an integer, got '2.5'"):
        integer_at_least(1)("2.5")


def test_positive_float():
    assert positive_float("0.25") == 0.25
    for text, message in (("0", "expected a positive number"), ("-1", "expected a positive number"),
                          ("nan", "expected a positive number"), ("soon", "expected a number")):
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            positive_float(text)


def test_fraction():
    assert fraction("0.3") == 0.3 and fraction("1") == 1.0
    for text in ("0", "1.5", "nan", "most"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a fraction in \\(0, 1\\]"):
            fraction(text)


def test_unit_interval():
    assert unit_interval("0") == 0.0 and unit_interval("1") == 1.0 and unit_interval("0.5") == 0.5
    for text in ("-0.1", "1.5", "nan", "half"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a number in \\[0, 1\\]"):
            unit_interval(text)


def test_commands_refuse_a_zero_count():
    from larpose.cli import main

    for argv in (["export", "run", "--out", "b", "--iterations", "0"], ["bench", "--repeats", "0"],
                 ["reproduce", "--data", "d", "--out", "o", "--seeds", "0"],
                 ["train", "all", "--data", "d", "--out", "o", "--nproc", "0"],
                 ["train", "all", "--data", "d", "--out", "o", "--set", "epochs"],
                 ["export", "run", "--out", "b", "--translation-gain", "2"],
                 ["eval", "run", "--data", "d", "--translation-gain", "-1"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2, argv
