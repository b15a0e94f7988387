"""Bad arguments of the commands (bench, tradeoff) and the developer tools (pile, rest) are usage errors.

Every case fails while the arguments are read, before anything is simulated:
exit status 2 and a one-line ``PROG: error: ...`` naming the option, no traceback.
"""

from __future__ import annotations

import argparse

import pytest

from shapematch_warp.args import int_at_least, int_list, number_above, number_at_least, resolve_device
from shapematch_warp.cli import main as cli_main
from tools import bench_ab, pile, rest

BENCH = ["bench", "--quick", "--no-numpy", "--only", "large"]
PILE = ["pile", "--sizes", "10"]
AT_LEAST_1 = "must be an integer >= 1"

# (arguments, what the error line says after "PROG: error: ")
BAD = [
    ([*BENCH, "--substeps", "0"], f"argument --substeps: {AT_LEAST_1}"),
    ([*BENCH, "--repeats", "0"], f"argument --repeats: {AT_LEAST_1}"),
    ([*BENCH, "--objects", "0"], f"argument --objects: {AT_LEAST_1}"),
    ([*BENCH, "--threads", "0"], f"argument --threads: {AT_LEAST_1}"),
    ([*BENCH, "--device", "nope"], "argument --device: Invalid device identifier: nope"),
    (["pile", "--sizes", "10,abc"], "argument --sizes: expected integers separated by commas"),
    (["pile", "--sizes", "0"], "argument --sizes: expected integers >= 1, got '0'"),
    ([*PILE, "--iterations", "0"], "argument --iterations: expected integers in [1, 16], got '0'"),
    ([*PILE, "--iterations", "2,17"], "argument --iterations: expected integers in [1, 16], got '2,17'"),
    ([*PILE, "--substeps", "0"], f"argument --substeps: {AT_LEAST_1}"),
    ([*PILE, "--frames", "0"], f"argument --frames: {AT_LEAST_1}"),
    ([*PILE, "--settle", "-1"], "argument --settle: must be an integer >= 0"),
    (["rest", "--threads", "0"], f"argument --threads: {AT_LEAST_1}"),
    (["rest", "--substeps", "0,2"], "argument --substeps: expected integers >= 1"),
    (["tradeoff", "--ref-start", "0"], f"argument --ref-start: {AT_LEAST_1}"),
    (["tradeoff", "--ref-max", "0"], f"argument --ref-max: {AT_LEAST_1}"),
    (["tradeoff", "--threads", "0"], f"argument --threads: {AT_LEAST_1}"),
    (
        ["tradeoff", "--knobs", "model,speed"],
        "argument --knobs: expected names of arithmetic, model, fit separated by commas, got 'model,speed'",
    ),
    (["tradeoff", "--frames", "0"], f"argument --frames: {AT_LEAST_1}"),
    (["tradeoff", "--objects", "0"], f"argument --objects: {AT_LEAST_1}"),
    (["tradeoff", "--ref-tol", "0"], "argument --ref-tol: must be a finite number > 0"),
    (["tradeoff", "--ref-tol", "nan"], "argument --ref-tol: must be a finite number > 0"),
    (["tradeoff", "--friction", "-1"], "argument --friction: must be a finite number >= 0"),
    (["tradeoff", "--device", "nope"], "argument --device: Invalid device identifier: nope"),
    (["tradeoff", "--ref-start", "64", "--ref-max", "32"], "--ref-max (32) must be >= --ref-start (64)"),
    # --quick takes an asked-for reference start (it ignored it before) against its own cap of 32.
    (["tradeoff", "--quick", "--ref-start", "64"], "--ref-max (32) must be >= --ref-start (64)"),
    (["bench_ab", "HEAD", "--settle", "-1"], "argument --settle: must be a finite number >= 0"),
]


TOOLS = {"pile": pile.main, "rest": rest.main, "bench_ab": bench_ab.main}


def _prog(argv: list[str]) -> str:
    return f"python -m tools.{argv[0]}" if argv[0] in TOOLS else f"shapematch {argv[0]}"


def _main(argv: list[str]) -> int:
    """The command's or the tool's entry point on ``argv`` (its name first)."""
    return TOOLS[argv[0]](argv[1:]) if argv[0] in TOOLS else cli_main(argv)


@pytest.mark.parametrize("argv, message", BAD, ids=[f"{a[0]} {' '.join(a[-2:])}" for a, _ in BAD])
def test_bad_tool_arguments_are_usage_errors(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # tradeoff's default output folder is relative
    prog = _prog(argv)
    assert _main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.splitlines()[-1].startswith(f"{prog}: error: {message}"), err
    assert list(tmp_path.iterdir()) == []


def test_tradeoff_output_that_is_a_file_is_a_usage_error(tmp_path, capsys):
    taken = tmp_path / "taken"
    taken.write_text("")
    assert cli_main(["tradeoff", "--out", str(taken)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("shapematch tradeoff: error: --out: cannot make folder") and err.count("\n") == 1


@pytest.mark.parametrize("argv", [["bench"], ["pile"], ["rest"], ["tradeoff"]])
def test_tool_help_returns_0(argv, capsys):
    assert _main([*argv, "--help"]) == 0
    assert capsys.readouterr().out.startswith(f"usage: {_prog(argv)} ")


def test_int_at_least():
    assert int_at_least(0)("0") == 0 and int_at_least(1)("12") == 12
    for text in ("0", "-3", "1.5", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError, match=r"must be an integer >= 1, got"):
            int_at_least(1)(text)


def test_int_list():
    assert int_list()("2,16") == [2, 16] and int_list()(" 4, 8,") == [4, 8]
    assert int_list(1, 16)("1,16") == [1, 16]
    with pytest.raises(argparse.ArgumentTypeError, match="expected integers separated by commas, got '2,x'"):
        int_list()("2,x")
    for text in ("0", ",", "3,-1"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected integers >= 1, got '{text}'"):
            int_list()(text)
    with pytest.raises(argparse.ArgumentTypeError, match=r"expected integers in \[1, 16\], got '2,17'"):
        int_list(1, 16)("2,17")


def test_numbers():
    assert number_above(0)("1e-6") == 1e-6 and number_at_least(0)("0") == 0.0
    for parse, text in [(number_above(0), "0"), (number_at_least(0), "-1")]:
        with pytest.raises(argparse.ArgumentTypeError, match="must be a finite number"):
            parse(text)
    for text in ("nan", "inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="must be a finite number"):
            number_at_least(0)(text)


def test_resolve_device():
    assert resolve_device("cpu").is_cpu
    with pytest.raises(ValueError, match=r"Invalid device identifier: nope$"):
        resolve_device("nope")
