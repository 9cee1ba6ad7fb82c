"""The one matcher of predictions to the truth (autonomy.perception.matching)."""

import numpy as np

from autonomy.flight.run_summary import map_error as _map_error
from autonomy.perception.matching import match_to_truth


def test_one_to_one_inside_the_gate_minimising_total_distance():
    truth = np.array([[0.0, 0.0], [1.0, 0.0]])
    pred = np.array([[0.45, 0.0], [0.9, 0.0], [5.0, 5.0]])
    pairs = match_to_truth(pred, truth, 0.6)
    # greedy nearest would give both predictions to truth 1; one to one gives each its own
    assert sorted(map(tuple, pairs.tolist())) == [(0, 0), (1, 1)]
    assert len(match_to_truth(pred, truth, 0.05)) == 0            # nothing inside a tight gate
    assert len(match_to_truth(np.zeros((0, 2)), truth, 1.0)) == 0
    # a gate per truth (a disc's radius): only truth 1's wide disc takes a far prediction
    assert match_to_truth(np.array([[2.5, 0.0]]), truth, np.array([0.2, 2.0])).tolist() == [[0, 1]]


def test_map_recall_counts_an_obstacle_once_however_many_tracks_sit_on_it(tmp_path):
    obstacles = np.array([[5.0, 0.0], [8.0, 0.0]])
    for name, tracks in (("agent_0", []), ("agent_1", [[5.1, 0.0], [4.9, 0.05]]), ("agent_2", [])):
        line = {"t_s": 1.0, "map": [{"ne_m": t} for t in tracks]}
        (tmp_path / f"{name}.jsonl").write_text(__import__("json").dumps(line) + "\n")
    m = _map_error(sorted(tmp_path.glob("agent_*.jsonl")), obstacles, covered=np.array([True, True]))
    # follower 1: two tracks on one obstacle: recall 1/2 (not 2/2), precision 1/2; follower 2: nothing
    assert m["map_recall_mean"] == 0.25 and m["map_recall_min"] == 0.0
    assert m["map_precision_mean"] == 0.5
