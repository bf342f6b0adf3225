"""Fine-tuning from another run (the paper's Q2): the update metrics on a hand-made parameter
update, the parameter groups of every model, and one tiny source run + one tiny fine-tune."""

from __future__ import annotations

import importlib.util
import json
import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from configs import common
from tests.train.common import REPO, tiny_config, write_dataset
from wavelet_jax.train import ConfigError, finetune, train_and_evaluate
from wavelet_jax.checkpoint import load_policy
from wavelet_jax.policies import build_policy, zeros_batch

# --------------------------------------------------------------------------------------------------
# Metrics on a hand-made update
# --------------------------------------------------------------------------------------------------

LAYOUT = finetune.DecoderLayout(
    decoder=("se2md_decoders", "band_proj"), subbands=("se2md_decoders", "band_proj"), names=("A3", "D3", "D2", "D1")
)


def _hand_made():
    """theta_0 and theta = theta_0 + delta with known squared norms per group.

    theta_0: subband decoder kernels 1 (6 per band), Pi_R kernels 2 (4 x 4 = 16 per band), biases
    0 -> 22 per band, 88 over the decoders; encoder 1 (3), action head 1 (2) -> 93 in all.
    delta: A3 = 1^2 = 1, D3 = 1 + 1 = 2, D2 = 2^2 + 2^2 = 8, D1 = 3^2 + 4^2 = 25 (decoders 36),
    encoder 8^2 = 64 (whole model 100); a frozen leaf moves by 100 but is masked out.
    """
    init = {
        "se2md_decoders": {"decoders": {"decoder": {"w": np.ones((4, 3, 2)), "b": np.zeros((4, 5))}}},
        "band_proj": {"kernel": np.full((4, 2, 2), 2.0), "bias": np.zeros((4, 2))},
        "encoder": {"w": np.ones((3,))},
        "action_head": {"kernel": np.ones((2,))},
        "frozen_norm": {"scale": np.ones((2,))},
    }
    delta = jax.tree.map(np.zeros_like, init)
    w, b = delta["se2md_decoders"]["decoders"]["decoder"]["w"], delta["band_proj"]["bias"]
    w[0, 0, 0] = 1.0  # A3
    w[1, 2, 1] = 1.0  # D3
    b[1, 0] = 1.0
    w[2, 1, 0] = 2.0  # D2
    delta["se2md_decoders"]["decoders"]["decoder"]["b"][2, 4] = -2.0
    w[3, 0, 1] = 3.0  # D1
    b[3, 1] = -4.0
    delta["encoder"]["w"][1] = 8.0
    delta["frozen_norm"]["scale"][0] = 100.0
    trainable = jax.tree.map(lambda _: True, init)
    trainable["frozen_norm"]["scale"] = False
    theta = jax.tree.map(lambda a, d: (a + d).astype(np.float32), init, delta)
    return jax.tree.map(lambda a: a.astype(np.float32), init), theta, trainable


def test_update_metrics_on_hand_made_update():
    init, theta, trainable = _hand_made()
    sq = finetune.update_sq_norms(theta, init, LAYOUT, trainable)
    np.testing.assert_allclose(np.asarray(sq["delta_subband"]), [1.0, 2.0, 8.0, 25.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(sq["init_subband"]), [22.0] * 4, rtol=1e-6)
    assert float(sq["delta_decoder"]) == pytest.approx(36.0) and float(sq["init_decoder"]) == pytest.approx(88.0)
    assert float(sq["delta_model"]) == pytest.approx(100.0) and float(sq["init_model"]) == pytest.approx(93.0)

    # Two seeds, the second with twice the update: shares and R_fine are scale-free, norms double.
    theta2 = jax.tree.map(lambda t, a: 2 * t - a, theta, init)
    stack = lambda *ts: jax.tree.map(lambda *xs: jnp.stack(xs), *ts)  # noqa: E731
    rows = finetune.summarize(
        jax.vmap(lambda p, p0: finetune.update_sq_norms(p, p0, LAYOUT, trainable))(stack(theta, theta2), stack(init, init)),
        LAYOUT,
    )
    for k, row in zip((1.0, 2.0), rows):
        assert row["whole_norm"] == pytest.approx(10.0 * k)
        assert row["whole_rel"] == pytest.approx(10.0 * k / math.sqrt(93.0))
        assert row["decoder_norm"] == pytest.approx(6.0 * k)
        assert row["decoder_rel"] == pytest.approx(6.0 * k / math.sqrt(88.0))
        for name, s in zip(LAYOUT.names, (1.0, 2.0, 8.0, 25.0)):
            assert row["subband_norm"][name] == pytest.approx(k * math.sqrt(s))
            assert row["subband_rel"][name] == pytest.approx(k * math.sqrt(s) / math.sqrt(22.0))
            assert row["subband_share"][name] == pytest.approx(s / 36.0)
        assert row["r_fine"] == pytest.approx((8.0 + 25.0) / 36.0)

    # Without the mask the frozen leaf counts in the whole model (not in the decoders).
    unmasked = finetune.update_sq_norms(theta, init, LAYOUT)
    assert float(unmasked["delta_model"]) == pytest.approx(100.0 + 100.0**2)
    assert float(unmasked["delta_decoder"]) == pytest.approx(36.0)


def test_r_fine_edge_cases_and_bad_input():
    assert finetune.r_fine([1.0, 1.0, 1.0, 1.0], finetune.subband_names(3)) == pytest.approx(0.5)  # even spread
    assert finetune.r_fine([0.0, 0.0, 0.0, 3.0], ("A3", "D3", "D2", "D1")) == pytest.approx(1.0)
    assert finetune.r_fine([3.0, 1.0], finetune.subband_names(1)) == pytest.approx(0.25)  # S = 1: D1 only
    assert finetune.r_fine([1.0, 1.0, 1.0], ("A2", "D2", "D1")) == pytest.approx(2 / 3)
    assert math.isnan(finetune.r_fine([0.0] * 4, finetune.subband_names(3)))
    with pytest.raises(ValueError, match="3 squared norms"):
        finetune.r_fine([1.0, 2.0, 3.0], finetune.subband_names(3))
    init, theta, _ = _hand_made()
    with pytest.raises(ValueError, match="no decoder entry 'band_proj'"):
        finetune.update_sq_norms({k: v for k, v in theta.items() if k != "band_proj"},
                                 {k: v for k, v in init.items() if k != "band_proj"}, LAYOUT)
    three = finetune.DecoderLayout(decoder=LAYOUT.decoder, subbands=LAYOUT.subbands, names=("A2", "D2", "D1"))
    with pytest.raises(ValueError, match="leading subband axis of size 3"):
        finetune.update_sq_norms(theta, init, three)


@pytest.mark.parametrize(
    "arg, decoder, names",
    [
        ("smoke,no_wpm", ("se2md_decoders", "band_proj"), ("A3", "D3", "D2", "D1")),
        ("smoke,no_wpm,no_wavelet", ("decoder", "decoder_proj"), ()),
        ("smoke,no_wpm,no_se2md", ("shared_decoder", "shared_proj"), ()),
        ("smoke,act", ("decoder",), ()),
    ],
)
def test_decoder_layout_matches_each_model(arg, decoder, names):
    """The groups name real parameters of each model; the subband axis has S + 1 entries."""
    c = common.get_config("transfer_plus", arg)
    layout = finetune.decoder_layout(c)
    assert layout.decoder == decoder and layout.names == names
    pdef = build_policy(c)
    params = jax.eval_shape(pdef.init, jax.random.key(0), zeros_batch(c, 1))["params"]
    sq = jax.eval_shape(lambda p: finetune.update_sq_norms(p, p, layout), params)
    assert ("delta_subband" in sq) == bool(names)
    if names:
        assert sq["delta_subband"].shape == (4,)


def test_subband_names_follow_the_models_decoders():
    """Entry r of the SE2MD parameter axis decodes subband names[r]: moving only the D1 slice of
    the decoder parameters changes only the decoded finest band (H / 2 steps) and gives R_fine = 1;
    moving only the A3 slice changes only the coarsest approximation and gives R_fine = 0."""
    c = common.get_config("transfer_plus", "smoke,no_wpm")
    layout = finetune.decoder_layout(c)
    pdef = build_policy(c)
    H, d = int(c.horizon), int(c.model.d_model)
    lengths = pdef.cfg.band_lengths
    assert list(lengths) == [H // 8, H // 8, H // 4, H // 2]  # [A3, D3, D2, D1]
    z = jax.random.normal(jax.random.key(1), (2, H, d))
    h_t = jax.random.normal(jax.random.key(2), (2, 5, d))
    # Only the decoding path's parameters (the real modules, the rest of the model left out).
    params = pdef.module.init(jax.random.key(0), z, h_t, True, method="decode")["params"]
    decode = jax.jit(lambda p: pdef.module.apply({"params": p}, z, h_t, True, method="decode",
                                                 mutable=["intermediates"])[1]["intermediates"]["decoded_subbands"][0])
    before = decode(params)

    def moved(r):
        out = dict(params)
        for key in layout.subbands:
            out[key] = jax.tree.map(lambda x: x.at[r].add(0.05), params[key])
        return out

    for name, want_r_fine in (("D1", 1.0), ("A3", 0.0), ("D2", 1.0), ("D3", 0.0)):
        r = layout.names.index(name)
        p = moved(r)
        after = decode(p)
        changed = [not np.allclose(a, b, atol=1e-7) for a, b in zip(before, after)]
        assert changed == [i == r for i in range(len(lengths))], (name, changed)
        assert after[r].shape[1] == {"A3": H // 8, "D3": H // 8, "D2": H // 4, "D1": H // 2}[name]
        rows = finetune.summarize(jax.tree.map(lambda x: x[None], finetune.update_sq_norms(p, params, layout)), layout)
        assert rows[0]["r_fine"] == pytest.approx(want_r_fine)
        assert rows[0]["subband_share"][name] == pytest.approx(1.0)


def test_finetune_variant_and_method_labels():
    c = common.get_config("transfer_plus", "smoke,finetune")
    assert c.finetune.from_workdir == "runs/transfer_cube" and c.finetune.checkpoint == "best"
    assert (c.num_steps, c.val_every, c.eval.every) == (60, 20, 0)
    assert common.get_config("transfer_plus", "finetune").num_steps == 20_000  # a fifth of the paper's 100k
    o = common.get_config("transfer_plus", "smoke,finetune,finetune.from_workdir=/tmp/src")
    assert o.finetune.from_workdir == "/tmp/src"
    labels = [finetune.method_label(common.get_config("transfer_plus", a)) for a in ("smoke", "act", "no_wavelet", "no_se2md")]
    assert labels == ["Wavelet Policy", "ACT", "w/o WT", "w/o SE2MD"]


def test_success_entry_takes_the_last_stage_as_task_completion():
    row = {"step": 6, "split": "eval", "success_lift": [50.0, 75.0], "success_stack": [25.0, 50.0],
           "success_finish": [0.0, 25.0]}
    entry = finetune.success_entry(row, "loop")
    assert entry["final_success"] == [0.0, 25.0] and list(entry["success"]) == ["lift", "stack", "finish"]
    assert finetune.success_entry({"step": 6}, "x")["success"] is None


# --------------------------------------------------------------------------------------------------
# One tiny source run, one tiny fine-tune
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    # The synthetic data stands in for both tasks: what is tested is the plumbing, not the task.
    return write_dataset(tmp_path_factory.mktemp("finetune_data"))


@pytest.fixture(scope="module")
def source(data_dir, tmp_path_factory):
    """A 2-seed tiny Transfer Cube run of 4 steps (best checkpoint at step 4)."""
    wd = tmp_path_factory.mktemp("ft_source") / "transfer_cube"
    train_and_evaluate(tiny_config(data_dir, num_seeds=2, num_steps=4, val_every=4, checkpoint_every=4), wd)
    return wd


def _finetune_config(data_dir, source, **overrides):
    c = tiny_config(data_dir, num_seeds=2, num_steps=6, val_every=3, checkpoint_every=6, **overrides)
    c.task = "transfer_plus"
    c.finetune = ml_collections.ConfigDict(
        dict(common.get_config("transfer_plus", "smoke,finetune").finetune.to_dict(), from_workdir=str(source), eval_at_end=False)
    )
    return c


@pytest.fixture(scope="module")
def tuned(data_dir, source, tmp_path_factory):
    wd = tmp_path_factory.mktemp("ft_target") / "transfer_plus"
    summary = train_and_evaluate(_finetune_config(data_dir, source), wd)
    return wd, summary


def _np(tree):
    return [np.asarray(x, np.float64) for x in jax.tree.leaves(tree)]


def test_finetune_writes_metrics(tuned, source):
    wd, summary = tuned
    assert summary["steps"] == 6  # the step counter restarts: optimizer state is not taken over
    rec = json.loads((wd / "finetune.json").read_text())
    assert rec["method"] == "Wavelet Policy" and rec["subbands"] == ["A3", "D3", "D2", "D1"]
    assert rec["source"]["workdir"] == str(source.absolute()) and rec["source"]["step"] == 4
    assert rec["source"]["seeds"] == [0, 1]  # seed i from source seed i
    assert [h["step"] for h in rec["history"]] == [3, 6]
    final = rec["final"]
    assert final["step"] == 6 and final["wall_time_s"] > 0
    assert final["success"] is None and "eval_at_end" in final["success_source"]
    assert all(s in (3, 6) for s in final["steps_to_best"])
    assert all(s in (3, 6) for s in final["steps_to_converge"])

    # theta_0 is the source's best parameters: the reported update norms are those of the
    # fine-tuned checkpoint minus them, recomputed here in float64.
    src = load_policy(source, "best").variables["params"]
    new = load_policy(wd, "latest").variables["params"]
    for i, row in enumerate(final["seeds"]):
        d = [(a[i] - b[i]) for a, b in zip(_np(new), _np(src))]
        whole = math.sqrt(sum(float((x**2).sum()) for x in d))
        ref = math.sqrt(sum(float((b[i] ** 2).sum()) for b in _np(src)))
        assert row["whole_norm"] == pytest.approx(whole, rel=1e-4)
        assert row["whole_rel"] == pytest.approx(whole / ref, rel=1e-4)
        assert 0 < row["decoder_rel"] and 0 < row["r_fine"] < 1
        dec = [(a[i] - b[i]) for a, b in zip(_np(new["se2md_decoders"]) + _np(new["band_proj"]),
                                              _np(src["se2md_decoders"]) + _np(src["band_proj"]))]
        per_band = np.array([sum(float((x[r] ** 2).sum()) for x in dec) for r in range(4)])
        np.testing.assert_allclose([row["subband_norm"][n] for n in rec["subbands"]], np.sqrt(per_band), rtol=1e-4)
        assert row["r_fine"] == pytest.approx(per_band[2:].sum() / per_band.sum(), rel=1e-4)
        assert sum(row["subband_share"].values()) == pytest.approx(1.0)

    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    ft_rows = [r for r in rows if r["split"] == "finetune"]
    assert [r["step"] for r in ft_rows] == [3, 6] and len(ft_rows[0]["r_fine"]) == 2
    assert {"whole_rel", "decoder_rel", "subband_norm_D1", "subband_share_A3", "wall_time_s"} <= set(ft_rows[0])
    assert [r["step"] for r in rows if r["split"] == "finetune_final"] == [6]



def test_plot_script(tuned, tmp_path):
    spec = importlib.util.spec_from_file_location("plot_finetune", REPO / "bench" / "plot_finetune.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    wd, _ = tuned
    out = tmp_path / "plots"
    assert mod.main([str(wd.parent / "transfer_*"), "--out", str(out), "--time", "converge"]) == 0
    assert (out / "finetune_overall.png").stat().st_size > 0 and (out / "finetune_subbands.png").stat().st_size > 0
    summary = json.loads((out / "finetune_summary.json").read_text())
    wp = summary["methods"]["Wavelet Policy"]
    assert wp["seeds"] == 2 and len(wp["samples"]["r_fine"]) == 2
    assert wp["median"]["r_fine"] == pytest.approx(float(np.median(wp["samples"]["r_fine"])))


def test_rerun_evaluates_success_at_the_end(tuned, source, data_dir):
    """A finished run started again trains nothing, keeps its record and, with eval_at_end, adds
    the success of rollouts of the final parameters (the simulator replaced by a stand-in)."""
    wd, _ = tuned
    before = json.loads((wd / "finetune.json").read_text())["final"]
    seen = {}

    class StandIn:
        def __init__(self, config, pdef, stats):
            seen["episodes"] = int(config.eval.episodes)

        def __call__(self, variables):
            seen["params"] = [np.asarray(x) for x in jax.tree.leaves(variables["params"])]
            return {"success_lift": np.array([50.0, 100.0]), "success_stack": np.array([25.0, 75.0]),
                    "success_finish": np.array([0.0, 50.0])}

    c = _finetune_config(data_dir, source)
    c.finetune.eval_at_end = True
    again = train_and_evaluate(c, wd, make_evaluator=StandIn)
    assert again["steps"] == 6
    after = json.loads((wd / "finetune.json").read_text())["final"]
    assert after["wall_time_s"] == before["wall_time_s"] and after["seeds"] == before["seeds"]
    assert after["final_success"] == [0.0, 50.0] and after["success"]["lift"] == [50.0, 100.0]
    assert "final = stage 'finish'" in after["success_source"]
    for a, b in zip(seen["params"], _np(load_policy(wd, "latest").variables["params"])):
        np.testing.assert_array_equal(a, b)  # the final parameters were evaluated
    rows = [json.loads(l) for l in (wd / "metrics.jsonl").read_text().splitlines()]
    finals = [r for r in rows if r["split"] == "finetune_final"]
    assert "final_success" not in finals[0] and finals[-1]["final_success"] == [0.0, 50.0]


@pytest.mark.parametrize(
    "field, value, match",
    [
        ("model.d_model", 64, r"model\.d_model \(source 32, here 64\)"),
        ("horizon", 32, r"horizon \(source 16, here 32\)"),
        ("num_seeds", 3, "config.num_seeds = 3 but the fine-tuning source .* trained 2 seeds"),
        ("finetune.from_workdir", "/nonexistent/run", "no such directory"),
        ("finetune.checkpoint", "7", r"no checkpoint at step 7; available: \[4\]"),
        ("finetune.eval_at_end", True, "config.finetune.eval_at_end needs an evaluator: pass make_evaluator"),
    ],
)
def test_bad_source_fails_before_any_work(data_dir, source, tmp_path, field, value, match):
    c = _finetune_config(data_dir, source)
    c.data.dir = str(tmp_path / "no_data_yet")  # the run would stop later for the missing dataset
    node = c
    for p in field.split(".")[:-1]:
        node = node[p]
    node[field.split(".")[-1]] = value
    wd = tmp_path / "never"
    with pytest.raises(ConfigError, match=match):
        train_and_evaluate(c, wd)
    assert not wd.exists() and not (tmp_path / "no_data_yet").exists()
