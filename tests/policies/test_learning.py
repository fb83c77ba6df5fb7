"""policies.learning: distilling NLDMPF from Python, with the episodes run in order or by an injected mapper."""

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from policies.learning import DistillConfig, distill, run_in_order  # noqa: E402
from policies.student import ACTOR_PREFIXES, load_student, read_student, save_student  # noqa: E402

TINY = DistillConfig(scenario="free_flocking", rounds=2, episodes=1, duration=3.0, agents=(4, 4), gradient_steps=20,
                     batch_size=64, nldmpf={"qp_solver": "batched"})
"""Two rounds (behaviour cloning, one DAgger round) of one 3 s episode from the paper's start: seconds."""


def test_distill_from_python_in_order_or_by_a_mapper(tmp_path):
    path = distill(TINY, tmp_path / "in_order")
    student = load_student(path)
    assert student.name == "distilled"
    record = json.loads((tmp_path / "in_order" / "distill.json").read_text())
    assert [r["round"] for r in record["rounds"]] == [0, 1] and record["rounds"][1]["beta"] == TINY.beta(1)
    calls = []

    def mapper(episode, runs, desc):  # e.g. a Ray sweep; here: record the keys, run them in order
        calls.append([key for key, _ in runs])
        return run_in_order(episode, runs, desc)

    again = distill(TINY, tmp_path / "mapped", mapper)
    assert calls == [["round0_episode0"], ["round1_episode0"]]
    a, b = read_student(path)[0].state_dict(), read_student(again)[0].state_dict()  # the same actor (seeded)
    actor = [key for key in a if key.startswith(ACTOR_PREFIXES)]
    assert actor
    for key in actor:
        np.testing.assert_array_equal(a[key].numpy(), b[key].numpy(), err_msg=key)


def test_save_student_round_trips(tmp_path):
    policy, spec, stats, meta = read_student(distill(TINY, tmp_path / "run"))
    copy = save_student(tmp_path / "copy", policy, spec, stats, {**meta, "name": "copy"})
    assert copy.suffix == ".npz" and copy.with_suffix(".json").exists()
    assert load_student(copy).name == "copy"
    x = np.zeros((3, spec.obs_dim), dtype=np.float32)
    original = load_student(tmp_path / "run" / "student")
    np.testing.assert_array_equal(load_student(copy).act_batch(x), original.act_batch(x))
