"""One configuration, checked when it is made and passed whole; the CLI's choices are its."""

import argparse
import dataclasses

import numpy as np
import pytest

import jaxcgt
from jaxcgt import CGTConfig, RenderConfig, TraceConfig
from jaxcgt._src.cgt import _compact, _mailbox
from jaxcgt._src.config import resolve
from jaxcgt.cli import main as cli_main


@pytest.mark.parametrize("make, match", [
    (lambda: TraceConfig(method="bvh"), "method must be one of"),
    (lambda: TraceConfig(packet_size=5), "packet_size must be one of"),
    (lambda: TraceConfig(packet_size=True), "packet_size"),
    (lambda: TraceConfig(tiles="diagonal"), "tiles must be one of"),
    (lambda: TraceConfig(devices=0), "devices must be"),
    (lambda: TraceConfig(devices="some"), "devices must be"),
    (lambda: RenderConfig(mode="fancy"), "mode must be one of"),
    (lambda: CGTConfig(fetch=0), "fetch must be a positive int"),
    (lambda: CGTConfig(window=2.5), "window must be a positive int"),
    (lambda: CGTConfig(mailbox_size=48), "mailbox_size must be a power of 2"),
    (lambda: CGTConfig(refill=0), "refill must be a positive int"),
])
def test_a_bad_value_fails_when_the_config_is_made(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_flags_must_be_bools():
    with pytest.raises(TypeError, match="shadows"):
        RenderConfig(shadows="no")
    with pytest.raises(TypeError, match="mailbox"):
        CGTConfig(mailbox=1)


def test_configs_are_frozen_and_hashable():
    cfg = RenderConfig(method="dda", cgt=CGTConfig(fetch=32))
    assert hash(cfg) == hash(RenderConfig(method="dda", cgt=CGTConfig(fetch=32)))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.method = "cgt"
    assert isinstance(cfg, TraceConfig)       # a frame's config is also a query's


def test_options_override_the_config_and_cgt_knobs_reach_cgt():
    base = TraceConfig(method="dda", packet_size=16)
    cfg = resolve(TraceConfig, base, packet_size=4, mailbox=False, fetch=32, method=None)
    assert (cfg.method, cfg.packet_size, cfg.cgt.mailbox, cfg.cgt.fetch) == ("dda", 4, False, 32)
    assert resolve(TraceConfig, base) is base
    with pytest.raises(TypeError, match="unknown option"):
        resolve(TraceConfig, None, shadows=False)          # a frame option, not a query's
    with pytest.raises(TypeError, match="config must be"):
        resolve(RenderConfig, TraceConfig())
    traversal = cfg.traversal(any_hit=True, stats=True)
    assert (traversal.packet_size, traversal.any_hit, traversal.stats) == (4, True, True)


def test_cgt_knobs_from_the_public_api_never_change_a_hit():
    mesh = jaxcgt.builtin_scene("marbles")
    grid = jaxcgt.build_grid(mesh)
    o, d = jaxcgt.default_camera(mesh).rays(32, 32, 8)
    ref = jaxcgt.intersect(grid, o, d, method="brute")
    knobs = CGTConfig(fetch=16, test=4, window=4, lookahead=2, mailbox_size=8, batch=4,
                      persistent=False)
    hits, st = jaxcgt.intersect(grid, o, d, config=TraceConfig(cgt=knobs), stats=True)
    np.testing.assert_array_equal(np.asarray(hits.prim), np.asarray(ref.prim))
    np.testing.assert_allclose(np.asarray(hits.t), np.asarray(ref.t), rtol=1e-6)
    default = jaxcgt.intersect(grid, o, d, stats=True)[1]
    # a narrower fetch and test buffer take more iterations for the same work
    assert np.sum(np.asarray(st["iterations"])) > np.sum(np.asarray(default["iterations"]))


def test_a_render_config_is_passed_whole():
    anim = jaxcgt.builtin_animation("marbles")
    frame = anim.frame(0.0)
    cfg = RenderConfig(mode="raycast", method="dda", packet_size=4)
    a = jaxcgt.render_frame(anim.scene, frame, 24, 16, config=cfg)
    b = jaxcgt.render_frame(anim.scene, frame, 24, 16, mode="raycast", method="dda",
                            packet_size=4)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    r = jaxcgt.AnimationRenderer(anim, 24, 16, config=cfg, method="cgt")
    assert r.config == dataclasses.replace(cfg, method="cgt")


def _cli_parser_choices():
    """The choices of ``jaxcgt render``'s options, read from its parser."""
    captured = {}
    real = argparse.ArgumentParser.parse_args

    def grab(self, args=None, namespace=None):
        if self.prog == "jaxcgt":
            sub = next(a for a in self._actions if isinstance(a, argparse._SubParsersAction))
            for act in sub.choices["render"]._actions:
                if act.choices is not None:
                    captured[act.dest] = tuple(act.choices)
        raise SystemExit(0)
    argparse.ArgumentParser.parse_args = grab
    try:
        with pytest.raises(SystemExit):
            cli_main(["render", "marbles"])
    finally:
        argparse.ArgumentParser.parse_args = real
    return captured


def test_the_cli_choices_are_the_config_tuples():
    choices = _cli_parser_choices()
    assert choices == {"mode": jaxcgt.MODES, "method": jaxcgt.METHODS,
                       "packet": jaxcgt.PACKET_SIZES, "tiles": jaxcgt.TILES}


def test_compaction_puts_the_kth_candidate_in_the_kth_slot():
    cfg = CGTConfig(fetch=8, test=3)
    tri = np.array([10, 11, 12, 13, 14, 15, 16, 17], np.int32)
    cand = np.array([0, 1, 1, 0, 1, 1, 0, 1], bool)
    buf, cut, used = _compact(cfg, tri, cand, 8)
    assert np.asarray(buf).tolist() == [11, 12, 14]
    assert int(cut) == 5                       # consumed up to the 4th candidate, exclusive
    assert np.asarray(used).tolist() == [True] * 5 + [False] * 3
    buf, cut, _ = _compact(cfg, tri, np.zeros(8, bool), 6)
    assert np.asarray(buf).tolist() == [-1, -1, -1] and int(cut) == 6


def test_mailbox_drops_what_was_tested_and_repeats_within_a_fetch():
    # the mailbox is a table indexed by an id's low bits: 7 sits in entry 7 & 3 = 3
    cfg = CGTConfig(fetch=7, mailbox_size=4)
    mail = np.array([-1, -1, -1, 7], np.int32)
    tri = np.array([3, 5, 5, 9, 7, 9, 13], np.int32)
    cand = np.array([1, 1, 1, 1, 1, 0, 1], bool)
    boxed = np.asarray(_mailbox(cfg, mail, tri, cand)).tolist()
    # 3 shares 7's entry but is not 7: tested; the second 5 repeats the first; 7 was
    # tested; 13 shares the first 9's entry within the fetch but is not 9: tested
    assert boxed == [False, False, True, False, True, False, False]
    off = dataclasses.replace(cfg, mailbox=False)
    assert not np.asarray(_mailbox(off, mail, tri, cand)).any()
