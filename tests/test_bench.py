"""The benchmark's own checks: peers agree with us on the same rays, or are skipped."""

import mmap
import sys

import numpy as np
import pytest

import jaxcgt
import jaxcgt.bench as bench
from jaxcgt.bench.common import load_mesh_named, page_faults
from reference import reference_intersect


def test_peers_agree_on_the_same_rays_or_are_skipped():
    res = bench.bench_peers("marbles", 32, 32, runs=1)
    rows = {r["tracer"]: r for r in res["rows"]}
    assert rows["jaxcgt CGT 8x8"]["mrays_s"] > 0
    assert len(rows) == 1 + len(bench.PEERS)
    for name in bench.PEERS:
        r = rows[name]
        if "skipped" in r:
            assert "pip install" in r["skipped"]
        else:
            assert r["agree"] >= 0.99, (name, r["agree"])
            assert r["jaxcgt_over_peer"] > 0
    table = bench.markdown_peers([res])
    assert table.count("\n") == len(rows) + 1


def test_scale_benchmark_checks_bit_identity_and_reports_imbalance():
    res = bench.bench_scale(["marbles"], 32, 32, runs=1, farm_frames=0)
    assert [r["mode"] for r in res["frames"]] == ["raycast", "full"]
    assert all(r["mismatches"] == 0 and r["ms_1"] > 0 for r in res["frames"])
    assert [r["devices"] for r in res["imbalance"]] == [2, 4, 8, 16, 32, 64]
    assert res["tiles"][0]["packets"] == 16                  # 32x32 rays in 8x8 packets
    assert res["tiles"][0]["ms_per_packet"] > 0
    assert "steady frames/min" not in bench.markdown_scale(res)


def test_animated_benchmark_times_the_frames_animate_renders():
    """Beside the stage-timed frames, the submitted and encoded ones (`animate`'s path)."""
    res = bench.bench_animated("marbles", 32, 32, frames=2)
    for mode in ("raycast", "full"):
        assert res[mode]["encoded_ms"] > 0 and res[mode]["ms"] > 0
    assert res["mismatches"] == 0
    table = bench.markdown_animated([res])
    assert table.count("\n") == 2 and "(`animate`)" in table
    assert table.splitlines()[-1].count("|") == table.splitlines()[0].count("|")


def test_watertight_benchmark_counts_misses():
    rows = bench.bench_watertight(2048, runs=1, subdivisions=3)
    assert [r["method"] for r in rows] == ["cgt", "dda"]
    assert all(r["rays"] == 2048 and r["misses"] == 0 and r["run_s"] > 0 for r in rows)
    assert bench.markdown_watertight(rows).count("\n") == 3


def _scene_row(methods):
    row = {"scene": "marbles", "paper_scene": "Marbles (8.8K)", "triangles": 8650,
           "resolution": [20, 20, 20], "refs_per_tri": 3.0, "build_ms": 12.0,
           "build_compile_s": 1.0, "mismatches": 0}
    if "dda" in methods:
        row["dda"] = {"mrays_s": 1.0, "fps": 1.0, "compile_s": 2.0, "ms": 1000.0}
    if "cgt" in methods:
        row["cgt"] = {"8": {"mrays_s": 3.0, "fps": 3.0, "compile_s": 4.0, "ms": 333.0}}
    return row


@pytest.mark.parametrize("methods", [("cgt",), ("dda",), ("cgt", "dda")])
def test_the_scene_table_keeps_every_figure_whatever_the_methods(methods):
    result = {"machine": {"cpu": "cpu", "cores": 2, "jax": "0", "date": "today"},
              "local_devices": 2, "packets": [8], "scenes": [_scene_row(methods)]}
    table = bench.markdown(result)
    row = next(line for line in table.splitlines() if line.startswith("| marbles | Marbles"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 10                      # every column, none collapsed
    assert cells[:6] == ["marbles", "Marbles (8.8K)", "8650", "20x20x20", "3.00", "12.0"]
    assert cells[6] == ("1.00" if "dda" in methods else "-")
    assert cells[7] == ("3.00 (3.00)" if "cgt" in methods else "-")
    assert cells[8] == ("3.0x" if len(methods) == 2 else "-")
    assert cells[9] == "57.1"


def test_the_build_table_has_both_device_settings_the_sort_faults_and_the_peers():
    res = bench.bench_build_scaling(["ico5"], runs=1, peers=True)
    (row,) = res["rows"]
    assert row["sort"] in ("host", "packed", "wide") and row["refs"] > row["triangles"] == 20480
    assert row["build_ms"] > 0 and row["build_ms_sharded"] > 0 and row["mtris_s"] > 0
    line = next(x for x in bench.markdown_builds(res).splitlines() if x.startswith("| ico5 |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert len(cells) == 13 and cells[4] == row["sort"]
    assert all(c == "-" or float(c) > 0 for c in cells[11:])
    # page faults a build and their kernel time, where the platform counts them
    assert cells[10] == "-" or cells[10] == f"{row['page_faults']} ({row['kernel_ms']:.0f})"
    if sys.platform.startswith("linux"):                  # counted there: the column is filled
        assert row["page_faults"] >= 0 and row["kernel_ms"] >= 0 and cells[10] != "-"
        # and the counter counts: 64 MB mapped afresh and touched by every call (in 2 MB
        # pages where the kernel makes them huge). A fresh mapping, not NumPy's allocation:
        # glibc may serve that from memory an earlier test freed (0 faults once, in a run
        # of the whole suite)
        faults, _ = page_faults(_touch_fresh_pages, 3)
        assert faults >= 32


def _touch_fresh_pages(size=64 << 20):
    m = mmap.mmap(-1, size)
    pages = np.frombuffer(m, np.uint8)
    pages[::4096] = 1
    del pages                                     # no view may outlive the mapping
    m.close()


def test_the_work_table_reports_test_buffer_occupancy_and_retired_packets():
    res = bench.bench_scene("marbles", 64, 64, [8], ("cgt",), runs=1)
    w = res["tests_per_ray"]["mailbox=True,cull=True"]
    assert 0 < w["test_occupancy"] <= 1
    # the default camera frames the scene with a margin: corner packets miss the grid
    assert 0 < w["packets_loaded"] < 1
    assert w["iterations_per_loaded_packet"] >= 1
    result = {"machine": {"cpu": "cpu", "cores": 2, "jax": "0", "date": "today"},
              "local_devices": 2, "packets": [8], "scenes": [res]}
    row = next(line for line in bench.markdown(result).split("Work per packet")[1].splitlines()
               if line.startswith("| marbles |"))
    assert row.strip().endswith(f"| {w['test_occupancy']:.1%} |")


def test_the_interior_scene_is_benchmarked_from_inside():
    """``sibenik`` is traced from its nave (`scenes.VIEWS`: a view that fills the frame, as
    a room's does), not from the bounding-box view, which sees the cathedral from outside."""
    mesh = load_mesh_named("sibenik")
    if mesh is None:
        pytest.skip("the shared scenes are not here")
    cam = jaxcgt.scene_camera("sibenik", mesh)
    v = np.asarray(mesh.vertices)
    assert np.all((v.min(0) < cam.eye) & (cam.eye < v.max(0)))
    o, d = (np.asarray(a) for a in cam.rays(8, 8))
    t, prim = reference_intersect(v[np.asarray(mesh.faces)], o, d)
    assert np.all(prim >= 0)                         # walls, floor and vaults all round
    assert np.all(t < np.linalg.norm(v.max(0) - v.min(0)))
