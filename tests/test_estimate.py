"""Tests for shapematch_warp.estimate: counts, output size and memory, before anything is built."""

from __future__ import annotations

import dataclasses

import pytest

from shapematch_warp.estimate import estimate, format_bytes
from shapematch_warp.scene_file import parse_scene

GRID = """
[simulation]
frames = {frames}
[ground]
{extra}
[[objects]]
name = "ball"
mesh = {{ primitive = "icosphere", subdivisions = 1 }}
position = [0, 0, 1]
copies = {{ count = [{n}, 1, 1], spacing = 1.0 }}
{object_extra}
"""


def scene(frames=10, n=3, extra="", object_extra=""):
    return parse_scene(GRID.format(frames=frames, n=n, extra=extra, object_extra=object_extra))


def test_counts_and_frames_written():
    e = estimate(scene(frames=10, n=3))
    counts = (e.objects, e.vertices, e.groups, e.frames, e.frames_written, e.output_points)
    assert counts == (3, 126, 3, 10, 11, 126)
    s = scene(frames=10)
    assert estimate(s, frames=7).frames_written == 8
    assert estimate(s, output_settings=dataclasses.replace(s.output, frame_step=3)).frames_written == 4
    nothing = estimate(s, write=False)
    assert nothing.frames_written == 0 and nothing.file_bytes == 0


def test_file_size_grows_by_12_bytes_per_point_and_frame_per_vec3():
    s = scene(frames=10)
    base = estimate(s, output_settings=dataclasses.replace(s.output, velocities=False))
    more = estimate(s, frames=20, output_settings=dataclasses.replace(s.output, velocities=False))
    per_frame = (more.file_bytes - base.file_bytes) / 10
    assert per_frame == pytest.approx(126 * 12 + 3 * 40)
    vel = estimate(s, output_settings=dataclasses.replace(s.output, velocities=True))
    assert vel.file_bytes - base.file_bytes == 126 * 12 * 11
    assert estimate(s, usda=True).file_bytes > 2 * vel.file_bytes


def test_memory_grows_with_objects_precision_and_collisions():
    small, big = estimate(scene(n=10)), estimate(scene(n=1000))
    assert big.host_bytes > small.host_bytes and big.device_bytes > 50 * small.device_bytes / 2
    s = scene(n=1000)
    assert estimate(s, precision="float64").device_bytes > 1.5 * estimate(s).device_bytes
    col = estimate(scene(n=1000, extra="[collisions]"))
    assert col.host_bytes > big.host_bytes and col.device_bytes > big.device_bytes


def test_clusters_make_more_groups():
    e = estimate(scene(n=2, object_extra="clusters = { count = [2, 2, 2] }"))
    assert e.groups == 16
    assert estimate(scene(n=2, object_extra="clusters = { count = [5, 5, 5] }")).groups == 2 * 10  # 42 // 4
    assert e.host_bytes > estimate(scene(n=2)).host_bytes


def test_line_for_people():
    e = estimate(scene(frames=180, n=3))
    line = e.line()
    assert line.startswith("3 objects, 126 vertices, 181 frames: ~") and " MB memory, ~" in line
    assert line.endswith(" kB of USD")
    assert " on cuda:0" in e.line("cuda:0")
    big = estimate(scene(n=2000, frames=1))
    assert big.counts() == "2 000 objects, 84 000 vertices"
    assert estimate(scene(), write=False).line().endswith("no USD written")


@pytest.mark.parametrize(
    ("n", "text"), [(0, "0 B"), (999, "999 B"), (8_700_000, "8.7 MB"), (40_400_000, "40 MB"), (31e9, "31 GB")]
)
def test_format_bytes(n, text):
    assert format_bytes(n) == text
