"""Argument types shared by the command-line tools (``type=`` helpers of argparse).

A bad value becomes argparse's usage error, ``PROG: error: argument --x: ...``
with exit status 2, never a traceback or a silent fallback.
"""

from __future__ import annotations

import argparse
import math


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
