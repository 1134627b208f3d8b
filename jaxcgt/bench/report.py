"""Markdown tables of the suites' results (what BENCHMARKS.md quotes)."""

from __future__ import annotations

from .common import PAPER_FPS, PAPER_NOTES

def markdown(result):
    m = result["machine"]
    lines = [f"Machine: {m['cpu']}, {m['cores']} cores; jax {m['jax']}; {m['date']}; "
             f"{result['local_devices']} XLA devices", ""]
    lines.append("| scene | paper | tris | grid | refs/tri | build ms | DDA Mrays/s | "
                 + " | ".join(f"CGT{P} Mrays/s (fps)" for P in result["packets"])
                 + " | CGT/DDA | paper raycast fps |")
    lines.append("|" + "---|" * (9 + len(result["packets"])))
    for s in result["scenes"]:
        dda = s.get("dda", {})
        cg = s.get("cgt", {})
        best = max((v["mrays_s"] for v in cg.values()), default=None)
        sp = (best / dda["mrays_s"]) if best and dda else None
        paper = PAPER_FPS.get(s["paper_scene"] or "", (None,))[0]
        dda_cell = f"{dda['mrays_s']:.2f}" if dda else "-"
        lines.append(
            f"| {s['scene']} | {s['paper_scene'] or '-'} | {s['triangles']} | "
            f"{'x'.join(map(str, s['resolution']))}"
            f"{' (2 levels)' if s.get('levels') == 2 else ''}"
            f"{' auto' if s.get('levels_asked') == 'auto' else ''} | {s['refs_per_tri']:.2f} | "
            f"{s['build_ms']:.1f} | {dda_cell} | "
            + " | ".join(f"{cg[str(P)]['mrays_s']:.2f} ({cg[str(P)]['fps']:.2f})"
                         if str(P) in cg else "-" for P in result["packets"])
            + (f" | {sp:.1f}x" if sp else " | -") + f" | {paper if paper else '-'} |")
    lines += ["", "Triangle tests per ray (CGT, P = 8), by mailboxing / frustum culling:", "",
              "| scene | both | mailbox only | culling only | neither | mailbox saves | culling saves |",
              "|---|---|---|---|---|---|---|"]
    for s in result["scenes"]:
        t = s.get("tests_per_ray")
        if not t:
            continue
        g = lambda mb, c: t[f"mailbox={mb},cull={c}"]["ray_tests_per_ray"]
        lines.append(f"| {s['scene']} | {g(True, True):.1f} | {g(True, False):.1f} | "
                     f"{g(False, True):.1f} | {g(False, False):.1f} | "
                     f"{g(False, True) / max(g(True, True), 1e-9):.2f}x | "
                     f"{g(True, False) / max(g(True, True), 1e-9):.2f}x |")
    lines += ["", "Work per packet (CGT, P = 8, mailbox and culling; packets that miss the grid "
              "are never loaded):", "",
              "| scene | packets loaded | iterations per loaded packet | cells per packet | "
              "triangles per packet | test-buffer occupancy |", "|---|---|---|---|---|---|"]
    for s in result["scenes"]:
        w = (s.get("tests_per_ray") or {}).get("mailbox=True,cull=True")
        if not w or "test_occupancy" not in w:
            continue
        lines.append(f"| {s['scene']} | {w['packets_loaded']:.0%} | "
                     f"{w['iterations_per_loaded_packet']:.2f} | {w['cells_per_packet']:.1f} | "
                     f"{w['triangles_per_packet']:.2f} | {w['test_occupancy']:.1%} |")
    lines += ["", "Compile time (s, first call minus a warm call):", "",
              "| scene | build | DDA | " + " | ".join(f"CGT{P}" for P in result["packets"]) + " |",
              "|" + "---|" * (3 + len(result["packets"]))]
    for s in result["scenes"]:
        cg = s.get("cgt", {})
        dda_c = s["dda"]["compile_s"] if "dda" in s else None
        lines.append(f"| {s['scene']} | {s['build_compile_s']:.1f} | "
                     f"{'-' if dda_c is None else f'{dda_c:.1f}'} | "
                     + " | ".join(f"{cg[str(P)]['compile_s']:.1f}" if str(P) in cg else "-"
                                  for P in result["packets"]) + " |")
    dv = result.get("devices")
    if dv:
        lines += ["", f"Devices ({dv['scene']}, {dv['width']}x{dv['height']}; packets sharded "
                  "over XLA host devices):", "", "| method | packet | devices | ms | Mrays/s |",
                  "|---|---|---|---|---|"]
        for r in dv["rows"]:
            lines.append(f"| {r['method']} | {r['packet']} | {r['devices']} | {r['ms']:.0f} | "
                         f"{r['mrays_s']:.2f} |")
    if result.get("build_scaling"):
        lines += ["", markdown_builds(result["build_scaling"])]
    lines += ["", PAPER_NOTES]
    return "\n".join(lines)


def markdown_animated(rows):
    lines = ["| scene | paper scene | tris | grid | motion ms | build ms | raycast fps | full fps | "
             "full: primary / shade / shadows ms | paper raycast / full fps | ratio raycast / full | "
             "build share of raycast frame | encoded frame ms: raycast / full (`animate`) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        pr, pf = PAPER_FPS[r["paper_scene"]]
        rc, fu = r["raycast"], r["full"]
        lines.append(
            f"| {r['scene']} | {r['paper_scene']} | {r['triangles']} | "
            f"{'x'.join(map(str, r['resolution']))} | {fu.get('motion_ms', 0.0):.1f} | "
            f"{r['build_ms']:.1f} | {rc['fps']:.2f} | "
            f"{fu['fps']:.2f} | {fu['primary_ms']:.0f} / {fu['shade_ms']:.0f} / "
            f"{fu['shadows_ms']:.0f} | {pr} / {pf} | {rc['fps'] / pr:.2f} / {fu['fps'] / pf:.2f} | "
            f"{r['build_ms'] * rc['fps'] / 1e3:.0%} | "
            f"{_ms(rc.get('encoded_ms'))} / {_ms(fu.get('encoded_ms'))} |")
    return "\n".join(lines)


def _ms(x):
    return "-" if x is None else f"{x:.0f}"


def markdown_peers(results):
    lines = ["| scene | tris | tracer | build ms | cast ms | Mrays/s | jaxcgt / peer (speed) | "
             "build ratio (ours / peer) | same triangle |", "|---|---|---|---|---|---|---|---|---|"]
    for res in results:
        for r in res["rows"]:
            if "skipped" in r:
                lines.append(f"| {res['scene']} | {res['triangles']} | {r['tracer']} | "
                             f"skipped: {r['skipped']} | | | | | |")
                continue
            ratio = f"{r['jaxcgt_over_peer']:.2f}x" if "jaxcgt_over_peer" in r else "-"
            bratio = f"{r['build_ratio']:.2f}" if "build_ratio" in r else "-"
            lines.append(f"| {res['scene']} | {res['triangles']} | {r['tracer']} | "
                         f"{r['build_ms']:.1f} | {r['cast_ms']:.1f} | {r['mrays_s']:.2f} | "
                         f"{ratio} | {bratio} | {100 * r['agree']:.2f}% |")
    return "\n".join(lines)


def markdown_scale(res):
    lines = ["| scene | mode | 1 device ms | {0} devices ms | speed-up | 1-device stages "
             "build / primary / shade / shadows ms | identical |".format(
                 res["frames"][0]["devices"] if res["frames"] else 2),
             "|---|---|---|---|---|---|---|"]
    for r in res["frames"]:
        nd = r["devices"]
        st = r["stages_1"]
        lines.append(f"| {r['scene']} | {r['mode']} | {r['ms_1']:.0f} | {r[f'ms_{nd}']:.0f} | "
                     f"{r['speedup']:.2f}x | {st['build']:.0f} / {st['primary']:.0f} / "
                     f"{st['shade']:.0f} / {st['shadows']:.0f} | "
                     f"{'yes' if not r['mismatches'] else 'NO'} |")
    lines += ["", "Primary rays on all local devices, by tile assignment (ms, median of "
              "alternated runs), and one device's cost per 8x8 tile:", "",
              "| scene | interleaved | strided | contiguous | 1 device | ms per tile |",
              "|---|---|---|---|---|---|"]
    for r in res["tiles"]:
        lines.append(f"| {r['scene']} | {r['interleaved']:.0f} | {r['strided']:.0f} | "
                     f"{r['contiguous']:.0f} | {r['one_device_ms']:.0f} | "
                     f"{r['ms_per_packet']:.4f} |")
    lines += ["", "Load imbalance (max / mean of per-device loop iterations) on D devices:", "",
              "| scene | D | interleaved | strided | contiguous |", "|---|---|---|---|---|"]
    for r in res["imbalance"]:
        lines.append(f"| {r['scene']} | {r['devices']} | {r['interleaved']:.3f} | "
                     f"{r['strided']:.3f} | {r['contiguous']:.3f} |")
    if res["farm"]:
        lines += ["", "| farm scene | workers | frames | size | wall s (incl. start-up, "
                  "compile) | frames/min | steady frames/min |", "|---|---|---|---|---|---|---|"]
        for r in res["farm"]:
            lines.append(f"| {r['scene']} | {r['workers']} | {r['frames']} | {r['width']}x"
                         f"{r['height']} | {r['seconds']:.1f} | {r['fpm']:.1f} | "
                         f"{r['steady_fpm']:.1f} |")
    return "\n".join(lines)


def markdown_watertight(rows):
    out = ["| scene | tris | method | rays | misses | run s | Mrays/s | compile s |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['scene']} | {r['triangles']} | {r['method']} | {r['rays']} | "
                   f"{r['misses']} | {r['run_s']:.2f} | {r['mrays_s']:.2f} | "
                   f"{r['compile_s']:.1f} |")
    return "\n".join(out)


def markdown_incoherent(res):
    """The incoherent-ray table: first call (with compilation) and later calls apart."""
    lines = [f"{res['rays']} incoherent rays at {res['scene']} ({res['triangles']} triangles), "
             "hit points and normals", "",
             "| tracer | build ms (first) | cast ms (first) | cast ms | Mrays/s | "
             "jaxcgt CGT / peer | same triangle |", "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        if "skipped" in r:
            lines.append(f"| {r['tracer']} | skipped: {r['skipped']} | | | | | |")
            continue
        fb = f" ({r['first_build_ms']:.0f})" if "first_build_ms" in r else ""
        fc = f"{r['first_cast_ms']:.0f}" if "first_cast_ms" in r else "-"
        ratio = f"{r['jaxcgt_over_peer']:.3f}x" if "jaxcgt_over_peer" in r else "-"
        lines.append(f"| {r['tracer']} | {r['build_ms']:.1f}{fb} | {fc} | {r['cast_ms']:.1f} | "
                     f"{r['mrays_s']:.2f} | {ratio} | {100 * r['agree']:.2f}% |")
    return "\n".join(lines)


def markdown_gradients(rows):
    """Forward frame, gradient at fixed visibility, gradient with the edges' term."""
    out = ["| scene | tris | size | mode | forward ms | grad ms | grad + edges ms | "
           "edges / grad | temp MiB fwd / grad / +edges | compile s fwd / grad / +edges |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f, g, e = r["forward"], r["grad"], r["grad_edges"]
        out.append(f"| {r['scene']} | {r['triangles']} | {r['width']}x{r['height']} | "
                   f"{r['mode']} | {f['ms']:.0f} | {g['ms']:.0f} | {e['ms']:.0f} | "
                   f"{e['ms'] / g['ms']:.2f}x | {f['temp_mb']:.0f} / {g['temp_mb']:.0f} / "
                   f"{e['temp_mb']:.0f} | {f['compile_s']:.1f} / {g['compile_s']:.1f} / "
                   f"{e['compile_s']:.1f} |")
    return "\n".join(out)


def markdown_builds(bs):
    """The grid build scaling table (`suites.bench_build_scaling`)."""
    peer = lambda x: "-" if x is None else f"{x:.1f}"              # noqa: E731
    faults = lambda r: ("-" if r.get("page_faults") is None              # noqa: E731
                        else f"{r['page_faults']} ({r['kernel_ms']:.0f})")
    lines = ["Grid build scaling (per-frame rebuild at a fixed structure):", "",
             "| mesh | triangles | grid | refs | sort | build ms (default) | "
             "build ms (sharded) | M tris/s | M refs/s | peak MiB | page faults a build "
             "(kernel ms) | Embree ms | Mitsuba ms |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in bs["rows"]:
        lines.append(f"| {r['scene']} | {r['triangles']} | {'x'.join(map(str, r['resolution']))} "
                     f"| {r['refs']} | {r.get('sort', '-')} | {r['build_ms']:.1f} | "
                     f"{r.get('build_ms_sharded', float('nan')):.1f} "
                     f"({r.get('sharded_devices', '-')}) | {r.get('mtris_s', float('nan')):.2f} | "
                     f"{r.get('mrefs_s', float('nan')):.2f} | {r.get('peak_mb', 0):.0f} | "
                     f"{faults(r)} | {peer(r.get('embree_ms'))} | {peer(r.get('mitsuba_ms'))} |")
    if bs["ms_per_million_triangles"] is not None:
        lines.append(f"\nslope: {bs['ms_per_million_triangles']:.0f} ms per million triangles")
    return "\n".join(lines)
