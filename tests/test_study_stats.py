"""experiments.study_stats on synthetic inputs with known answers.

Seed-only bootstraps use hand-made AP values whose resampling distribution
is known; sequence bootstraps use match records built from synthetic frames
(`evdg.evaluation.coco`), where a detector is perfect on some sequences and
blind on others, so every resample's AP is known in closed form.
"""

import dataclasses

import numpy as np
import pytest

from evdg.evaluation import coco
from experiments import study_stats as st

H, W = 90, 160


def _frames(n_seq, frames_per_seq, hit, config="base"):
  """One GT box per frame; detected exactly (score by frame) where
  hit(sequence) is true, else not at all. Returns (gt, det, seq ids), the
  ids named as data_pipeline.generate names them."""
  gt, det, seqs = [], [], []
  for s in range(n_seq):
    for f in range(frames_per_seq):
      box = np.array([[10.0 + f, 10.0, 30.0, 20.0]])
      gt.append((box, np.array([0])))
      if hit(s):
        det.append((box, np.array([0.5 + 0.01 * f + 0.001 * s]),
                    np.array([0])))
      else:
        det.append((np.zeros((0, 4)), np.zeros(0), np.zeros(0, int)))
      seqs.append(f"evdg-small-{config}-t11r{s:02d}")
  return gt, det, seqs


def _records(n_seq, fps, hit, config="base"):
  gt, det, seqs = _frames(n_seq, fps, hit, config)
  m, rec = coco.coco_metrics_and_matches(gt, det, H, W, sequence_ids=seqs)
  return m["AP"], rec


def _recall_ap(recall):
  """AP of a detector with precision 1 up to `recall` (every IoU): the
  share of the 101 recall thresholds it reaches (0 without any detection:
  COCO's precision is 0 even at recall 0 then)."""
  if recall == 0:
    return 0.0
  return np.mean(np.linspace(0, 1, 101) <= recall + 1e-12)


# ---------------------------------------------------------------------------
# Seeds.


def test_seed_summary_mean_and_sample_std():
  ap = {"m": {0: {"base": 0.30, "e1": 0.50, "e2": 0.2},
              1: {"base": 0.40, "e1": 0.60, "e2": None},
              2: {"base": 0.50, "e1": 0.70, "e2": 0.3}}}
  s = st.seed_summary(ap)["m"]
  assert set(s["per_config"]) == {"base", "e1"}  # e2 lacks a seed
  assert s["per_config"]["base"]["mean"] == pytest.approx(40.0)
  assert s["per_config"]["base"]["std"] == pytest.approx(10.0)  # ddof = 1
  assert s["per_config"]["base"]["n"] == 3
  one = s["test_sets"]["1"]  # S_test^1 holds base and e1
  assert one["configs"] == ["base", "e1"]
  assert one["per_seed"] == pytest.approx([40.0, 50.0, 60.0])
  assert one["mean"] == pytest.approx(50.0)
  assert one["std"] == pytest.approx(10.0)
  assert "2" not in s["test_sets"]  # e2 is not in every seed
  single = st.seed_summary({"m": {0: {"base": 0.25}}})["m"]
  assert single["per_config"]["base"] == {"mean": 25.0, "std": None, "n": 1}


def test_seed_bootstrap_has_the_known_distribution():
  ap = {"m": {0: {"base": 0.2}, 1: {"base": 0.4}}}
  boot = st.bootstrap_ap(ap, None, n_boot=4000, seed=1)
  assert boot.resampled == "seeds" and "no match records" in boot.note
  s = boot.samples(st.config_ap("m", "base"))
  # Two seeds drawn with replacement: means 20 / 30 / 40 with p 1/4, 1/2,
  # 1/4.
  assert set(np.round(s, 9)) == {20.0, 30.0, 40.0}
  assert np.mean(np.isclose(s, 30.0)) == pytest.approx(0.5, abs=0.03)
  assert st.interval(s) == (pytest.approx(20.0), pytest.approx(40.0))
  e = st.estimate(st.config_ap("m", "base"), ap, boot)
  assert e["value"] == pytest.approx(30.0)
  assert (e["lo"], e["hi"]) == (pytest.approx(20.0), pytest.approx(40.0))
  # Deterministic for a seed, different for another.
  again = st.bootstrap_ap(ap, None, n_boot=4000, seed=1)
  np.testing.assert_array_equal(again.ap["m"], boot.ap["m"])
  other = st.bootstrap_ap(ap, None, n_boot=4000, seed=2)
  assert not np.array_equal(other.ap["m"], boot.ap["m"])


def test_one_seed_without_records_gives_no_interval():
  ap = {"m": {0: {"base": 0.3, "e3": 0.1}}}
  boot = st.bootstrap_ap(ap, None, n_boot=50)
  assert boot.resampled == "none"
  e = st.estimate(st.config_ap("m", "e3") - st.config_ap("m", "base"), ap,
                  boot)
  assert e["value"] == pytest.approx(-20.0)
  assert e["lo"] is None and e["hi"] is None
  assert "nothing to resample" in st.describe(boot, 2.0)
  with pytest.raises(ValueError, match="n_boot"):
    st.bootstrap_ap(ap, None, n_boot=0)


# ---------------------------------------------------------------------------
# Sequences, from match records.


def test_sequence_bootstrap_recomputes_ap_on_the_drawn_sequences():
  n_seq, fps = 4, 3
  ap_good, good = _records(n_seq, fps, lambda s: True)  # AP 1 everywhere
  ap_half, half = _records(n_seq, fps, lambda s: s < 2)  # blind on 2, 3
  assert ap_good == pytest.approx(1.0)
  assert ap_half == pytest.approx(_recall_ap(0.5))
  ap = {"joint": {0: {"base": ap_good}}, "static": {0: {"base": ap_half}}}
  recs = {"joint": {0: {"base": good}}, "static": {0: {"base": half}}}
  boot = st.bootstrap_ap(ap, recs, n_boot=300, seed=3)
  assert boot.resampled == "sequences" and not boot.note
  assert "; one seed per model" in st.describe(boot, 2.0)
  # Redraw the sequence counts as the bootstrap did (its first draw).
  rng = np.random.default_rng(3)
  counts = rng.multinomial(n_seq, np.full(n_seq, 1 / n_seq), size=300)
  share = counts[:, :2].sum(1) / n_seq  # recall of the half-blind model
  expect = 100 * np.array([_recall_ap(r) for r in share])
  np.testing.assert_allclose(boot.ap["static"][:, 0], expect, atol=1e-9)
  np.testing.assert_allclose(boot.ap["joint"][:, 0], 100.0)
  d = st.estimate(st.config_ap("joint", "base") -
                  st.config_ap("static", "base"), ap, boot)
  assert d["value"] == pytest.approx(100 * (1 - _recall_ap(0.5)))
  lo, hi = np.percentile(100 - expect, [2.5, 97.5])
  assert (d["lo"], d["hi"]) == (pytest.approx(lo), pytest.approx(hi))
  # Draws with only the seen sequences happen: the interval reaches 0.
  assert d["lo"] == pytest.approx(0.0) and d["hi"] > 40
  assert st.sign_verdict(d["lo"], d["hi"], 1) == "inconclusive"


def test_scene_key_matches_a_scene_across_configurations():
  assert st.scene_key("evdg-small-e3-t11r09", "e3") == st.scene_key(
      "evdg-small-base-t11r09", "base") == "evdg-small--t11r09"
  assert st.scene_key("evdg-small-e3-t11r09", "e3") != st.scene_key(
      "evdg-small-e3-t12r09", "e3")
  assert st.scene_key("carla/town11/route0/e13", "e13") == (
      "carla/town11/route0/")
  assert st.scene_key("gen1/seq_e3x", "e3") == "gen1/seq_e3x"  # no part


def test_paired_draws_cancel_and_zero_variance_gives_zero_width():
  n_seq, fps = 6, 2
  hit = lambda s: s % 2 == 0
  ap_a, rec_a = _records(n_seq, fps, hit)
  _, rec_a3 = _records(n_seq, fps, hit, "e3")  # same scenes, E3's ids
  _, rec_b = _records(n_seq, fps, hit)  # identical to a
  _, rec_b3 = _records(n_seq, fps, hit, "e3")
  ap = {m: {k: {"base": ap_a, "e3": ap_a} for k in (0, 1)}
        for m in ("rvt_static", "rvt_joint")}
  recs = {m: {k: {"base": r, "e3": r3} for k in (0, 1)}
          for m, r, r3 in (("rvt_static", rec_a, rec_a3),
                           ("rvt_joint", rec_b, rec_b3))}
  boot = st.bootstrap_ap(ap, recs, n_boot=200, seed=0)
  assert boot.resampled == "sequences+seeds" and boot.paired
  # A configuration without frames of some scene is still paired.
  part = {m: {k: dict(v, e3=r.subset(np.arange(8))) for k, v in by.items()}
          for m, by in recs.items() for r in [recs[m][0]["e3"]]}
  part_ap = {m: {k: {"base": ap_a, "e3": part[m][k]["e3"].metrics()["AP"]}
                 for k in (0, 1)} for m in part}
  assert st.bootstrap_ap(part_ap, part, n_boot=5).paired
  one = boot.samples(st.config_ap("rvt_joint", "base"))
  assert np.ptp(one) > 10  # each model's AP does vary with the draw ...
  # ... but the draw is the same for every model and configuration.
  for stat in (st.config_ap("rvt_joint", "base") -
               st.config_ap("rvt_static", "base"),
               st.config_ap("rvt_static", "e3") -
               st.config_ap("rvt_static", "base")):
    e = st.estimate(stat, ap, boot)
    assert e["value"] == 0 and e["lo"] == 0 and e["hi"] == 0
  # Test scenes that differ between configurations: drawn from the union,
  # not paired, so E3 - E_base varies from draw to draw.
  _, other = _records(n_seq, fps, hit, "e3")
  other = dataclasses.replace(other, sequence_id=np.char.replace(
      other.sequence_id, "t11", "t12"))
  recs["rvt_static"] = {k: {"base": rec_a, "e3": other} for k in (0, 1)}
  boot = st.bootstrap_ap(ap, recs, n_boot=200, seed=0)
  assert not boot.paired and "not paired" in st.describe(boot, 2.0)
  e = st.estimate(st.config_ap("rvt_static", "e3") -
                  st.config_ap("rvt_static", "base"), ap, boot)
  assert e["value"] == 0 and e["lo"] < 0 < e["hi"]
  # A detector perfect on every sequence: zero variance, zero width.
  ap_p, rec_p = _records(n_seq, fps, lambda s: True)
  boot = st.bootstrap_ap({"m": {0: {"base": ap_p}, 1: {"base": ap_p}}},
                         {"m": {0: {"base": rec_p}, 1: {"base": rec_p}}},
                         n_boot=100)
  e = st.estimate(st.config_ap("m", "base"),
                  {"m": {0: {"base": ap_p}, 1: {"base": ap_p}}}, boot)
  assert e["lo"] == e["hi"] == pytest.approx(100.0)


def test_a_single_test_sequence_is_not_resampled():
  ap1, rec = _records(1, 4, lambda s: True)
  ap = {"m": {0: {"base": ap1}}}
  boot = st.bootstrap_ap(ap, {"m": {0: {"base": rec}}}, n_boot=10)
  assert boot.resampled == "none" and boot.note == "one test sequence only"
  assert st.estimate(st.config_ap("m", "base"), ap, boot)["lo"] is None
  two = {"m": {0: {"base": ap1}, 1: {"base": ap1}}}
  boot = st.bootstrap_ap(two, {"m": {0: {"base": rec}, 1: {"base": rec}}},
                         n_boot=10)
  assert boot.resampled == "seeds"


def test_records_that_do_not_reproduce_the_results_are_not_used():
  ap_a, rec = _records(3, 2, lambda s: s == 0)
  ap = {"m": {0: {"base": ap_a}, 1: {"base": ap_a + 0.1}}}
  recs = {"m": {0: {"base": rec}, 1: {"base": rec}}}
  assert "stale" in st.check_records(ap, recs)
  boot = st.bootstrap_ap(ap, recs, n_boot=20)
  assert boot.resampled == "seeds" and "stale" in boot.note
  assert "seeds of each model only" in st.describe(boot, 2.0)
  assert "no match records for m seed 1" in st.check_records(
      ap, {"m": {0: {"base": rec}}})


# ---------------------------------------------------------------------------
# Verdicts and the findings table.


@pytest.mark.parametrize("lo,hi,direction,want", [
    (0.5, 3.0, 1, "agrees"), (-3.0, -0.5, 1, "disagrees"),
    (-1.0, 2.0, 1, "inconclusive"), (0.0, 2.0, 1, "inconclusive"),
    (-3.0, -0.5, -1, "agrees"), (0.5, 3.0, -1, "disagrees"),
    (None, None, 1, "inconclusive")])
def test_sign_verdict(lo, hi, direction, want):
  assert st.sign_verdict(lo, hi, direction) == want


@pytest.mark.parametrize("lo,hi,tol,want", [
    (-1.0, 1.5, 2.0, "agrees"), (-2.0, 2.0, 2.0, "agrees"),
    (2.5, 4.0, 2.0, "disagrees"), (-9.0, -2.1, 2.0, "disagrees"),
    (-1.0, 3.0, 2.0, "inconclusive"), (-3.0, 3.0, 2.0, "inconclusive"),
    (-1.0, 3.0, 3.0, "agrees"), (-1.0, 3.0, 0.5, "inconclusive"),
    (None, 1.0, 2.0, "inconclusive")])
def test_flat_verdict(lo, hi, tol, want):
  assert st.flat_verdict(lo, hi, tol) == want


def test_bad_verdict_arguments():
  with pytest.raises(ValueError, match="direction"):
    st.sign_verdict(1.0, 2.0, 0)
  with pytest.raises(ValueError, match="tolerance"):
    st.flat_verdict(1.0, 2.0, -1.0)


def _four_models():
  """Two seeds per model; values chosen so every interval is known."""
  base = {"base": 0.40, "e3": 0.20, "e7": 0.45, "e9": 0.40, "e4": 0.41,
          "e5": 0.45}
  ap = {}
  for m, shift in (("rvt_static", 0.0), ("rvt_joint", 0.05),
                   ("ssms_static", 0.0), ("ssms_joint", 0.05)):
    ap[m] = {k: {c: v + shift for c, v in base.items()} for k in (0, 1)}
  # E6 of RVT static varies with the seed: E6 - E_base is -1 or +3.
  ap["rvt_static"][0]["e6"] = 0.39
  ap["rvt_static"][1]["e6"] = 0.43
  return ap


def test_findings_rows_and_verdicts():
  ap = _four_models()
  boot = st.bootstrap_ap(ap, None, n_boot=2000, seed=0)
  rows = {r["label"]: r for r in st.findings(ap, boot, tolerance=2.0)}
  drop = {c: rows[f"RVT static drops: {c} − E_base"]
          for c in ("E3", "E7", "E9")}
  assert drop["E3"]["value"] == pytest.approx(-20.0)
  assert drop["E3"]["lo"] == drop["E3"]["hi"] == pytest.approx(-20.0)
  assert drop["E3"]["paper"] == pytest.approx(23.74 - 45.63)
  assert drop["E3"]["paper_text"] == "45.6 → 23.7 (-21.9)"
  assert [drop[c]["verdict"] for c in ("E3", "E7", "E9")] == [
      "agrees", "disagrees", "inconclusive"]
  flat = {c: rows[f"RVT refractory flat (±2): {c} − E_base"]
          for c in ("E4", "E5", "E6")}
  assert [flat[c]["verdict"] for c in ("E4", "E5", "E6")] == [
      "agrees", "disagrees", "inconclusive"]
  assert (flat["E6"]["lo"], flat["E6"]["hi"]) == (pytest.approx(-1.0),
                                                  pytest.approx(3.0))
  wide = {r["label"]: r for r in st.findings(ap, boot, tolerance=3.0)}
  assert wide["RVT refractory flat (±3): E6 − E_base"]["verdict"] == "agrees"
  # Joint is +5 points on every configuration; SSMS equals RVT (except
  # RVT's E6). S_test^1 is averaged over the configurations present.
  joint = [r for r in rows.values() if r["finding"] == "joint"]
  assert {r["label"].split(": ")[1].split(" average")[0] for r in joint} == {
      "S_test^1", "S_test^2"}  # no E10-E13 evaluated
  for r in joint:
    assert r["verdict"] == "agrees" and r["lo"] > 0
  ssms_joint = [r for r in rows.values() if r["finding"] == "ssms"
                and "(joint)" in r["label"]]
  for r in ssms_joint:
    assert r["value"] == pytest.approx(0.0) and r["verdict"] == "inconclusive"
  # RVT static's E6 has no SSMS counterpart: compared without it.
  s1 = rows["SSMS ≥ RVT (static): S_test^1 average, ours over E_base, E3, "
            "E4, E7, E9"]
  assert s1["configs"] == ["base", "e3", "e4", "e7", "e9"]
  assert s1["paper"] == pytest.approx(38.18 - 34.63, abs=0.01)
  table = st.findings_table(list(rows.values()))
  assert "| RVT static drops: E3 − E_base | 45.6 → 23.7 (-21.9) | -20.00 " \
      "[-20.00, -20.00] | agrees |" in table


def test_differences_table():
  ap = _four_models()
  boot = st.bootstrap_ap(ap, None, n_boot=500, seed=0)
  rows = st.differences(ap, boot)
  assert [(r["backbone"], r["test_set"]) for r in rows] == [
      ("rvt", "1"), ("rvt", "2"), ("ssms", "1"), ("ssms", "2")]
  r = rows[2]  # SSMS: no seed variation at all
  assert r["difference"]["value"] == pytest.approx(5.0)
  assert r["difference"]["lo"] == r["difference"]["hi"] == pytest.approx(5.0)
  assert r["static"]["std"] == pytest.approx(0.0)
  assert r["paper"] == pytest.approx(42.42 - 38.18, abs=0.01)
  md = st.differences_table(rows)
  assert "| SSMS | S_test^1 |" in md and "+5.00 [+5.00, +5.00]" in md
  tables = st.seed_tables(st.seed_summary(ap))
  assert "| S_test^1 | E_base | 40.00 ± 0.00 |" in tables
  assert "| E6 | 41.00 ± 2.83 |" in tables


def test_randomized_models_are_compared_with_joint_and_static():
  """A randomized RVT model 2 points above joint on every configuration,
  with seeds that shift it by +-1: randomized − joint is 2 ± 1 on every
  set; the rows carry no paper figure (the paper has no such model)."""
  ap = _four_models()
  ap["rvt_randomized"] = {
      k: {c: v + 0.02 + (0.01 if k else -0.01)
          for c, v in ap["rvt_joint"][0].items()} for k in (0, 1)}
  boot = st.bootstrap_ap(ap, None, n_boot=2000, seed=0)
  rows = st.versus(ap, boot, "randomized", "joint")
  assert [(r["backbone"], r["test_set"]) for r in rows] == [
      ("rvt", "1"), ("rvt", "2")]  # no ssms_randomized
  for r in rows:
    assert r["a"] == "rvt_randomized" and r["b"] == "rvt_joint"
    assert r["difference"]["value"] == pytest.approx(2.0)
    assert r["difference"]["lo"] == pytest.approx(1.0)
    assert r["difference"]["hi"] == pytest.approx(3.0)
  table = st.versus_table(rows, "randomized", "joint")
  assert "| RVT | S_test^2 |" in table and "+2.00 [+1.00, +3.00]" in table
  found = [r for r in st.findings(ap, boot) if r["finding"] == "randomized"]
  labels = {r["label"].split(":")[0] for r in found}
  assert labels == {"RVT randomized > joint", "RVT randomized > static"}
  for r in found:
    assert r["paper"] is None and r["paper_text"] == "not in the paper"
    assert r["verdict"] == "agrees"


def test_the_interval_splits_into_its_seed_and_scene_parts():
  """resample='seeds' holds the scenes fixed (the AP of each seed as
  evaluated), 'scenes' keeps every seed once: two seeds that differ while
  their scenes agree leave all the width to the seeds, and the reverse."""
  n_seq, fps = 4, 3
  ap_good, good = _records(n_seq, fps, lambda s: True)
  ap_half, half = _records(n_seq, fps, lambda s: s < 2)
  ap = {"m": {0: {"base": ap_good}, 1: {"base": ap_half}}}
  recs = {"m": {0: {"base": good}, 1: {"base": half}}}
  both = st.bootstrap_ap(ap, recs, n_boot=400, seed=0)
  seeds = st.bootstrap_ap(ap, recs, n_boot=400, seed=0, resample="seeds")
  scenes = st.bootstrap_ap(ap, recs, n_boot=400, seed=0, resample="scenes")
  assert (both.resampled, seeds.resampled, scenes.resampled) == (
      "sequences+seeds", "seeds", "sequences")
  assert "scenes held fixed" in seeds.note
  # Seeds alone: each draw is a mean of the two seeds' own APs.
  assert set(np.round(seeds.ap["m"][:, 0], 6)) <= {
      round(100 * ap_good, 6), round(100 * ap_half, 6),
      round(50 * (ap_good + ap_half), 6)}
  # Scenes alone: both seeds in every draw, only the scenes vary.
  assert np.ptp(scenes.ap["m"][:, 0]) > 0
  with pytest.raises(ValueError, match="resample must be one of"):
    st.bootstrap_ap(ap, recs, n_boot=5, resample="configs")
