"""The official benchmark rules, each on a hand-built case (reference/benchmark.md)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from builders import BED, CHAIR, TABLE, cad_id, model, prediction, scan, scan_pose
from scan2cad.core.annotations import derive_appearances, write_annotations, write_appearances
from scan2cad.core.evaluate import Thresholds, evaluate, read_prediction_dir
from scan2cad.core.results import Alignment, write_predictions_csv


def run(tmp_path, scans, predictions: dict, appearances=None):
    """Write a dataset and CSVs, then score them the way the CLI does."""
    write_annotations(tmp_path / "full_annotations.json", scans)
    if appearances is not None:
        write_appearances(tmp_path / "cad_appearances.json", appearances)
    pred_dir = tmp_path / "pred"
    pred_dir.mkdir(exist_ok=True)
    for id_scan, alignments in predictions.items():
        write_predictions_csv(pred_dir / f"{id_scan}.csv", alignments)
    annotations = {s.id_scan: s for s in scans}
    apps = appearances if appearances is not None else derive_appearances(scans)
    return evaluate(annotations, read_prediction_dir(pred_dir, set(annotations)), apps)


def test_exact_predictions_score_everything(tmp_path):
    s = scan("s0", [model(CHAIR, "c", scan_pose([1, 2, 0.4], 30, (0.5, 0.9, 0.6))),
                    model(TABLE, "t", scan_pose([2, 1, 0.5], -70, (1.4, 0.8, 0.9)))])
    ev = run(tmp_path, [s], {"s0": [prediction(m, s) for m in s.models]})
    assert ev.instance_average == 1.0 and ev.class_average == 1.0 and ev.n_objects == 2


@pytest.mark.parametrize("dt, dyaw, s_factor, ok", [
    ((0.19, 0, 0), 0, (1, 1, 1), True), ((0.21, 0, 0), 0, (1, 1, 1), False),
    ((0.1, 0.1, 0.1), 0, (1, 1, 1), True),        # 0.173 m in all
    ((0.12, 0.12, 0.12), 0, (1, 1, 1), False),    # 0.208 m in all
    ((0, 0, 0), 19.5, (1, 1, 1), True), ((0, 0, 0), 20.5, (1, 1, 1), False),
    ((0, 0, 0), 0, (1.19, 1.19, 1.19), True), ((0, 0, 0), 0, (1.21, 1.21, 1.21), False),
    ((0, 0, 0), 0, (1.5, 0.5, 1.0), True),        # opposite axis errors cancel in the mean ratio
    ((0, 0, 0), 0, (0.79, 0.79, 0.79), False),
])
def test_thresholds_on_translation_rotation_and_mean_scale(tmp_path, dt, dyaw, s_factor, ok):
    s = scan("s0", [model(CHAIR, "c", scan_pose([1, 2, 0.4], 10, (0.5, 0.9, 0.6)))])
    ev = run(tmp_path, [s], {"s0": [prediction(s.models[0], s, dt, dyaw, s_factor)]})
    assert ev.instance_average == (1.0 if ok else 0.0)


def test_symmetry_is_that_of_the_predicted_model(tmp_path):
    sym_table = model(TABLE, "round", scan_pose([2, 1, 0.5], 0, (1, 0.8, 1)), sym="__SYM_ROTATE_UP_2")
    plain_table = model(TABLE, "plain", scan_pose([5, 1, 0.5], 0, (1, 0.8, 1)))
    s = scan("s0", [sym_table, plain_table])
    # Turned by 180 degrees: right for the C2 model, 180 degrees off for the plain one.
    ev = run(tmp_path, [s], {"s0": [prediction(sym_table, s, dyaw=180)]})
    assert ev.n_correct == 1
    ev = run(tmp_path, [s], {"s0": [prediction(sym_table, s, dyaw=180, id_cad=plain_table.id_cad)]})
    assert ev.n_correct == 0
    # The ground truth's own tag does not count: a C2 model predicted on the plain object passes.
    ev = run(tmp_path, [s], {"s0": [prediction(plain_table, s, dyaw=180, id_cad=sym_table.id_cad)]})
    assert ev.n_correct == 1


def test_c_infinity_uses_ten_degree_steps(tmp_path):
    b = model("02747177", "bin", scan_pose([1, 1, 0.2], 0, (0.3, 0.4, 0.3)), sym="__SYM_ROTATE_UP_INF")
    s = scan("s0", [b])
    assert run(tmp_path, [s], {"s0": [prediction(b, s, dyaw=137)]}).n_correct == 1  # 3 deg from 140


def test_appearance_cap_is_spent_by_rows_that_fail(tmp_path):
    a = model(CHAIR, "a", scan_pose([1, 1, 0.4]))
    b = model(CHAIR, "b", scan_pose([3, 1, 0.4]))
    s = scan("s0", [a, b])
    # Key a appears once: a failing row of a uses it up, so a correct second row of a is skipped.
    ev = run(tmp_path, [s], {"s0": [prediction(a, s, dt=(1, 0, 0)), prediction(a, s)]})
    assert ev.n_correct == 0
    ev = run(tmp_path, [s], {"s0": [prediction(a, s), prediction(a, s, id_cad=b.id_cad, dt=(2, 0, 0))]})
    assert ev.n_correct == 2  # the same category may match with another CAD id


def test_model_not_in_appearances_is_skipped(tmp_path):
    a = model(CHAIR, "a", scan_pose([1, 1, 0.4]))
    s = scan("s0", [a])
    assert run(tmp_path, [s], {"s0": [prediction(a, s, id_cad=cad_id("unknown"))]}).n_correct == 0
    # cad_appearances.json, when present, is the authority (here it allows the unknown model).
    apps = {"s0": {f"{CHAIR}_{cad_id('unknown')}": 1}}
    assert run(tmp_path, [s], {"s0": [prediction(a, s, id_cad=cad_id("unknown"))]}, apps).n_correct == 1


def test_first_passing_ground_truth_in_annotation_order(tmp_path):
    g1 = model(CHAIR, "a", scan_pose([1.00, 1, 0.4]))
    g2 = model(CHAIR, "a", scan_pose([1.15, 1, 0.4]))
    s = scan("s0", [g1, g2])
    # p1 is nearer g2 but takes g1 (first that passes); p2 then finds g1 gone and g2 too far.
    p1 = prediction(g1, s, dt=(0.14, 0, 0))
    p2 = prediction(g1, s, dt=(-0.10, 0, 0))
    assert run(tmp_path, [s], {"s0": [p1, p2]}).n_correct == 1
    assert run(tmp_path, [s], {"s0": [p2, p1]}).n_correct == 2


def test_category_must_match(tmp_path):
    c = model(CHAIR, "c", scan_pose([1, 1, 0.4]))
    t = model(TABLE, "t", scan_pose([3, 1, 0.4]))
    s = scan("s0", [c, t])
    # A table model placed exactly on the chair does not count for the chair.
    ev = run(tmp_path, [s], {"s0": [prediction(c, s, catid=TABLE, id_cad=t.id_cad)]})
    assert ev.n_correct == 0


def test_center_convention_of_the_csv(tmp_path):
    c = model(CHAIR, "c", scan_pose([1, 1, 0.4], 0, (2.0, 2.0, 2.0)), center=(0.08, 0.1, 0.05))
    s = scan("s0", [c])
    assert run(tmp_path, [s], {"s0": [prediction(c, s)]}).n_correct == 1
    # The raw translation written as it is (centre ignored) lands 0.27 m off and fails.
    raw = prediction(c, s)
    ignored = Alignment(raw.catid, raw.id_cad, raw.pose, np.zeros(3), raw.bbox)
    assert run(tmp_path, [s], {"s0": [ignored]}).n_correct == 0


def test_scans_without_csv_are_left_out_and_empty_csv_counts_zero(tmp_path):
    s0 = scan("s0", [model(CHAIR, "c", scan_pose([1, 1, 0.4]))])
    s1 = scan("s1", [model(CHAIR, "c", scan_pose([1, 1, 0.4])), model(TABLE, "t", scan_pose([2, 1, 0.4]))])
    ev = run(tmp_path, [s0, s1], {"s0": [prediction(s0.models[0], s0)]})
    assert (ev.n_scans, ev.n_objects, ev.instance_average) == (1, 1, 1.0)
    ev = run(tmp_path, [s0, s1], {"s0": [prediction(s0.models[0], s0)], "s1": []})
    assert (ev.n_scans, ev.n_objects, ev.n_correct) == (2, 3, 1)


def test_other_counts_in_the_class_average(tmp_path):
    c1, c2 = model(CHAIR, "c", scan_pose([1, 1, 0.4])), model(CHAIR, "c", scan_pose([3, 1, 0.4]))
    bed = model(BED, "bed", scan_pose([2, 3, 0.3], 0, (2, 0.6, 1.6)))
    s = scan("s0", [c1, c2, bed])
    ev = run(tmp_path, [s], {"s0": [prediction(c1, s), prediction(c2, s)]})
    assert ev.per_class == {"chair": 1.0, "other": 0.0}
    assert ev.class_average == pytest.approx(0.5) and ev.instance_average == pytest.approx(2 / 3)


def test_thresholds_are_inclusive_and_configurable(tmp_path):
    c = model(CHAIR, "c", scan_pose([1, 1, 0.4]))
    s = scan("s0", [c])
    write_annotations(tmp_path / "full_annotations.json", [s])
    write_predictions_csv(tmp_path / "s0.csv", [prediction(c, s, dt=(0.125, 0, 0))])  # exact in binary
    preds = read_prediction_dir(tmp_path)
    apps = derive_appearances([s])
    assert evaluate({"s0": s}, preds, apps, Thresholds(translation=0.125)).n_correct == 1
    assert evaluate({"s0": s}, preds, apps, Thresholds(translation=0.12)).n_correct == 0


def test_cli_writes_the_json_contract_and_a_plot(tmp_path):
    c = model(CHAIR, "c", scan_pose([1, 1, 0.4]))
    t = model(TABLE, "t", scan_pose([3, 1, 0.4]))
    s = scan("s0", [c, t])
    write_annotations(tmp_path / "full_annotations.json", [s])
    (tmp_path / "pred").mkdir()
    write_predictions_csv(tmp_path / "pred" / "s0.csv", [prediction(c, s), prediction(t, s, dt=(0.5, 0, 0))])
    out = tmp_path / "eval.json"
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "evaluate", "--data", str(tmp_path),
                           "--predictions", str(tmp_path / "pred"), "--json", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "| chair | table | class avg | instance avg |" in proc.stdout
    data = json.loads(out.read_text())
    assert data["instance_average"] == 0.5 and data["class_average"] == 0.5 and data["n_objects"] == 2
    assert data["per_class"] == {"chair": 1.0, "table": 0.0}
    missed = [o for o in data["predictions"] if o["catid_cad"] == TABLE][0]
    assert missed["matched_gt"] == -1 and missed["translation_error_m"] == pytest.approx(0.5)
    assert out.with_suffix(".png").stat().st_size > 10_000


def test_cli_reports_bad_input_without_a_traceback(tmp_path):
    (tmp_path / "full_annotations.json").write_text("[{\"id_scan\": \"s0\",")
    (tmp_path / "pred").mkdir()
    proc = subprocess.run([sys.executable, "-m", "scan2cad", "evaluate", "--data", str(tmp_path),
                           "--predictions", str(tmp_path / "pred")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "full_annotations.json" in proc.stderr and "malformed JSON" in proc.stderr
    assert "Traceback" not in proc.stderr
