"""Argument types shared by the command-line tools (``type=`` helpers of argparse).

A bad value becomes argparse's usage error, ``PROG: error: argument --x: ...``
with exit status 2, never a traceback or a silent fallback.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal


def int_at_least(minimum: int):
    """An argparse ``type`` for integers >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = None
        if n is None or n < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return n

    return parse


def int_list(minimum: int = 1, maximum: int | None = None):
    """An argparse ``type`` for comma-separated integers, each in [``minimum``, ``maximum``]."""

    def parse(text: str) -> list[int]:
        try:
            values = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected integers separated by commas, got {text!r}") from None
        if not values or min(values) < minimum or (maximum is not None and max(values) > maximum):
            span = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
            raise argparse.ArgumentTypeError(f"expected integers {span}, got {text!r}")
        return values

    return parse


def _number(text: str, ok, what: str) -> float:
    try:
        x = float(text)
    except ValueError:
        x = math.nan
    if not (math.isfinite(x) and ok(x)):
        raise argparse.ArgumentTypeError(f"must be a finite number {what}, got {text!r}")
    return x


def number_above(bound: float):
    """An argparse ``type`` for finite numbers > ``bound``."""
    return lambda text: _number(text, lambda x: x > bound, f"> {bound:g}")


def number_between(low: float, high: float):
    """An argparse ``type`` for finite numbers in the open interval (``low``, ``high``)."""
    return lambda text: _number(text, lambda x: low < x < high, f"in ({low:g}, {high:g})")


def number_at_least(bound: float):
    """An argparse ``type`` for finite numbers >= ``bound``."""
    return lambda text: _number(text, lambda x: x >= bound, f">= {bound:g}")


def resolve_device(text: str):
    """The Warp device named ``text``; ValueError (with a hint where CUDA is missing) if there is none."""
    import warp as wp

    # Warp's greeting and module-load lines would mix with the tools' output.
    wp.config.log_level = wp.LOG_WARNING
    try:
        return wp.get_device(text)
    except (ValueError, RuntimeError) as exc:
        no_cuda = text.startswith("cuda") and wp.get_cuda_device_count() == 0
        hint = "; this machine has no CUDA device, use --device cpu" if no_cuda else ""
        raise ValueError(f"{exc}{hint}") from None


def device(text: str):
    """An argparse ``type`` for a Warp device name (see :func:`resolve_device`)."""
    try:
        return resolve_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_SIZE_UNITS = {"": 1, "K": 10**3, "M": 10**6, "G": 10**9, "T": 10**12}


def byte_size(text: str) -> int:
    """An argparse ``type`` for a memory size [B]: a number of bytes, or with a unit.

    ``K``, ``M``, ``G``, ``T`` (also ``KB`` .. ``TB``) are powers of 1000, as
    the sizes ``shapematch run`` prints; ``KiB`` .. ``TiB`` powers of 1024.
    Case does not matter: ``8G``, ``8gb``, ``512MiB``, ``0.5T``.
    """
    s = text.strip().upper()
    binary = s.endswith("IB")
    s = s[:-2] if binary else s.removesuffix("B")
    unit = s[-1] if s and s[-1] in "KMGT" else ""
    try:
        value = float(s[: len(s) - len(unit)]) if unit or not binary else math.nan
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a size like 8G, 512M or a number of bytes, got {text!r}")
    scale = 1024 ** ("KMGT".index(unit) + 1) if binary else _SIZE_UNITS[unit]
    return int(value * scale)


# Printed by Warp's native library when it initialises on a machine without
# the NVIDIA driver, even where the CPU device is all that is wanted.
_NO_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"


def init_warp(verbose: bool = False) -> None:
    """Initialises Warp: quietly, or with all of Warp's own messages where ``verbose``.

    Quiet means Warp's greeting and module-load lines are off and its
    native CUDA-driver warning (a machine without a GPU) is dropped; any
    other native message still reaches stderr. A later request for a CUDA
    device gets :func:`resolve_device`'s error instead.
    """
    import os
    import sys
    import tempfile

    import warp as wp

    if verbose:
        wp.config.log_level = wp.LOG_INFO
        wp.init()
        return
    wp.config.log_level = wp.LOG_WARNING
    # The warning comes from C, straight to file descriptor 2: catch it there.
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode(errors="replace")
    rest = "".join(line for line in text.splitlines(keepends=True) if _NO_DRIVER_WARNING not in line)
    if rest:
        sys.stderr.write(rest)
        sys.stderr.flush()


@contextlib.contextmanager
def handling_sigterm(handler):
    """Runs the block with ``handler`` for SIGTERM, restoring the previous one after.

    Off the main thread, where Python cannot install handlers, signals are left alone.
    """
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:
        previous = None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
