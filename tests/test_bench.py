"""The benchmark's own checks: peers agree with us on the same rays, or are skipped."""

import jaxcgt.bench as bench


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


def test_watertight_benchmark_counts_misses():
    rows = bench.bench_watertight(2048, runs=1, subdivisions=3)
    assert [r["method"] for r in rows] == ["cgt", "dda"]
    assert all(r["rays"] == 2048 and r["misses"] == 0 and r["run_s"] > 0 for r in rows)
    assert bench.markdown_watertight(rows).count("\n") == 3
