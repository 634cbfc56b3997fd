"""Pruning's learned candidate ranker: its training labels, its trees as JSON, its weight on the rank."""
import json

import numpy as np
import pytest

from builders import CHAIR, TABLE, model, prediction, scan, scan_pose
from scan2cad.core.annotations import write_annotations
from scan2cad.core.candidate_ranker import FEATURES, CandidateRanker, fit_ranker, load_ranker, training_set
from scan2cad.core.pruning import PruneSettings, prune
from scan2cad.core.results import write_predictions_csv
from test_room_structure import BOARD, _room_scan, panel_on_board_and_on_wall

COMPATIBILITY = FEATURES.index("compatibility")


def _stump(feature: int, threshold: float, low: float, high: float) -> dict:
    """A ranker of one split: logit ``low`` at or below the threshold, ``high`` above."""
    return {"format": "scan2cad-candidate-ranker-1", "features": list(FEATURES), "baseline": 0.0,
            "trees": [{"feature": [feature, 0, 0], "threshold": [threshold, 0.0, 0.0], "left": [1, 0, 0],
                       "right": [2, 0, 0], "leaf": [0, 1, 1], "missing_left": [1, 0, 0], "value": [0.0, low, high]}]}


def test_candidates_are_labelled_by_the_benchmark_thresholds(tmp_path):
    s = scan("s0", [model(CHAIR, "c", scan_pose([1, 2, 0.4], 30, (0.5, 0.9, 0.6))),
                    model(TABLE, "t", scan_pose([3, 1, 0.5], -70, (1.4, 0.8, 0.9)))])
    write_annotations(tmp_path / "full_annotations.json", [s])
    chair, table = s.models
    rows = [prediction(chair, s), prediction(chair, s, dt=(0.3, 0, 0)), prediction(table, s, dyaw=25),
            prediction(table, s, s_factor=(1.1, 1.1, 1.1)), prediction(chair, s, dt=(2.0, -1.0, 0.1))]
    folder = tmp_path / "candidates"
    folder.mkdir()
    write_predictions_csv(folder / "s0.csv", rows)
    features = np.random.default_rng(0).random((len(rows), len(FEATURES)))
    np.save(folder / "s0.npy", features)
    X, y = training_set(tmp_path, folder)
    assert np.array_equal(X, features)
    assert y.tolist() == [True, False, False, True, False]
    np.save(folder / "s0.npy", features[:3])
    with pytest.raises(ValueError, match="5 rows but 3 feature rows"):
        training_set(tmp_path, folder)


def test_exported_trees_give_scikit_learns_probabilities_and_load_from_json(tmp_path):
    rng = np.random.default_rng(1)
    X = rng.random((3000, len(FEATURES)))
    # Right placements: a high surface fit and a closed back, or strong support: an interaction.
    y = ((X[:, 0] > 0.6) & (X[:, 6] > 0.3)) | (X[:, 5] > 0.9)
    spec = fit_ranker(X, y, iterations=100)      # raises if its trees disagree with scikit-learn's
    path = tmp_path / "ranker.json"
    path.write_text(json.dumps(spec))
    p = load_ranker(path).probability(X)
    assert np.allclose(p, CandidateRanker(spec).probability(X))
    assert np.mean((p > 0.5) == y) > 0.97         # the interaction is learnt


def test_a_ranker_that_is_not_one_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="no candidate ranker"):
        load_ranker(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not JSON"):
        load_ranker(tmp_path / "bad.json")
    spec = _stump(COMPATIBILITY, 0.5, -6.0, 6.0)
    with pytest.raises(ValueError, match="reads features"):
        CandidateRanker({**spec, "features": list(FEATURES[:-1])})
    with pytest.raises(ValueError, match="not a candidate ranker"):
        CandidateRanker({**spec, "format": "something else"})
    with pytest.raises(ValueError, match="both right and wrong"):
        fit_ranker(np.zeros((10, len(FEATURES))), np.ones(10, dtype=bool))


def test_the_rankers_probability_weighs_prunings_rank(tmp_path):
    scan_sdf = _room_scan([BOARD])
    df, surface, box, poses = panel_on_board_and_on_wall()      # on the board (right) and on bare wall
    args = (scan_sdf, poses, [0, 0], [surface], [box], [df])
    kw = dict(caps=[1], supports=[4, 6], compatibilities=[0.2, 0.9], energies=[1.0, 1.0])
    kept, _ = prune(*args, PruneSettings(), **kw)
    assert kept == [0]                               # the hand-made rank: the floor-and-wall share decides
    path = tmp_path / "ranker.json"
    path.write_text(json.dumps(_stump(COMPATIBILITY, 0.5, -6.0, 6.0)))
    kept, _ = prune(*args, PruneSettings(ranker=str(path)), **kw)
    assert kept == [1]                               # a ranker sure of the compatible one overrides it
    kept, _ = prune(*args, PruneSettings(ranker=str(path)), **{**kw, "compatibilities": [0.9, 0.2]})
    assert kept == [0]
    with pytest.raises(ValueError, match="compatibility and energy"):
        prune(*args, PruneSettings(ranker=str(path)), caps=[1], supports=[4, 6])
