"""Weight-space blending of a fine-tuned detector with its input (core.detector.blend)."""

from __future__ import annotations

import pytest
import torch

from core.detector import make_config
from core.detector.blend import blend_checkpoints, blend_weights, effective_weights
from core.detector.checkpoint import load_checkpoint, load_raw, save_checkpoint
from core.detector.model import CPM


def _ckpt(path, seed, stages=2, **extra):
    torch.manual_seed(seed)
    cfg = make_config("cpu", input_size=64, stages=stages)
    save_checkpoint(path, {"config": cfg.to_dict(), "state_dict": CPM(cfg).state_dict(), **extra})
    return path


def test_blend_is_the_straight_line_between_the_weights(tmp_path):
    base, tuned = _ckpt(tmp_path / "d0.pt", 0), _ckpt(tmp_path / "t.pt", 1, optimizer={"x": 1})
    out = blend_checkpoints(base, tuned, 0.25, tmp_path / "d1.pt")
    w0, wt = (effective_weights(load_raw(p), p) for p in (base, tuned))
    w1 = effective_weights(load_raw(out), out)
    for k, v in w1.items():
        if v.is_floating_point():
            assert torch.allclose(v, 0.75 * w0[k].float() + 0.25 * wt[k].float(), atol=1e-6), k
        else:
            assert torch.equal(v, wt[k])
    ck = load_checkpoint(out)  # an ordinary checkpoint: loads without either input
    assert ck["blend"]["alpha"] == 0.25 and "optimizer" not in ck
    assert torch.equal(blend_weights(w0, wt, 1.0)[next(iter(w0))], wt[next(iter(w0))].float())


def test_blend_refuses_different_networks_and_bad_alpha(tmp_path):
    base, other = _ckpt(tmp_path / "d0.pt", 0), _ckpt(tmp_path / "o.pt", 1, stages=3)
    with pytest.raises(ValueError, match="differ"):
        blend_checkpoints(base, other, 0.5, tmp_path / "x.pt")
    assert not (tmp_path / "x.pt").exists()
    w = effective_weights(load_raw(base), base)
    for a in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"\(0, 1\]"):
            blend_weights(w, w, a)


def test_cli_blend_flag(capsys):
    from app.cli import main

    for bad in ("0", "1.5", "nan", "half"):
        with pytest.raises(SystemExit) as exc:
            main(["round", "finish", "--blend", bad, "--db", "none.db"])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--blend" in err[0], err


def test_blends_are_anchored_to_the_first_model_of_the_lineage(tmp_path):
    from app.loop.finish import chain_root
    from db.store import Store

    with Store(tmp_path / "m.db") as store:
        d0 = store.add_model("d0", path="d0.pt", architecture="mediapipe")
        d1 = store.add_model("d1", path="d1.pt", architecture="mediapipe", parent_id=d0.id)
        d2 = store.add_model("d2", path="d2.pt", architecture="mediapipe", parent_id=d1.id)
        other = store.add_model("cpm", path="c.pt", architecture="cpu")
        mixed = store.add_model("m1", path="m.pt", architecture="mediapipe", parent_id=other.id)
        assert chain_root(store, d2).id == d0.id and chain_root(store, d0).id == d0.id
        assert chain_root(store, mixed).id == mixed.id  # never blended with another network
