"""csaot_dist/evaluate/ablations.py (`csaot ablations`): every variant is a valid one-map CSAOT job that changes exactly its part."""

from __future__ import annotations

import pytest

from csaot_dist.evaluate.generalize import cell_config


@pytest.fixture(scope="module")
def ablations():
    from csaot_dist.evaluate import ablations

    return ablations


def test_each_variant_changes_only_its_part(ablations):
    expected = {
        "full": {},
        "no-mop": {"use_mop": False},
        "noisy-gate": {"gate": "noisy"},
        "no-task": {"task_rewards": False},
        "no-lstm": {"use_lstm": False},
    }
    assert set(ablations.VARIANTS) == set(expected)
    for variant, changes in expected.items():
        g = ablations.generalization_config(
            variant, "SimpleLoop", [0, 4], 1234, 3, "smoke.yaml", ["runtime.envs_per_worker=2"]
        )
        assert g.methods == ["csaot"] and g.train_maps == g.test_maps == ["SimpleLoop"] and g.seeds == [0, 4]
        assert g.procedural.count == 0 and g.eval.episodes == 3
        cfg = cell_config(g, "csaot", "SimpleLoop", 4, 1.0, None)
        a = cfg.agents
        got = {"use_mop": a.use_mop, "gate": a.mop.gate, "task_rewards": a.task_rewards, "use_lstm": a.use_lstm}
        assert got == {"use_mop": True, "gate": "softmax", "task_rewards": True, "use_lstm": True, **changes}, variant
        assert cfg.runtime.budget.env_steps == 1234 and cfg.runtime.envs_per_worker == 2 and cfg.runtime.seed == 4
        assert cfg.env.frame_size == (64, 64)  # from the smoke base config
    with pytest.raises(SystemExit, match="unknown csaot variant 'no-brain'"):
        ablations.generalization_config("no-brain", "SimpleLoop", [0], 10, 1, "smoke.yaml", [])


def test_each_gt_variant_removes_only_its_switch(ablations):
    def switches(cfg):
        a = cfg.agents
        return {
            "curriculum": cfg.env.route_start.probability > 0,
            "teacher": a.teacher.enabled,
            "privileged": a.critic.privileged,
            "pretrained": a.encoder.kind == "pretrained",
            "supervised": a.first_layer == "supervised",
        }

    removed = {
        "full": None,
        "no-curriculum": "curriculum",
        "no-teacher": "teacher",
        "no-privileged-critic": "privileged",
        "no-pretrained-encoder": "pretrained",
        "no-supervised": "supervised",
    }
    assert set(ablations.GT_VARIANTS) == set(removed)
    for variant, switch in removed.items():
        g = ablations.generalization_config(
            variant, "SimpleLoop", [0], 1234, 3, "recommended/SimpleLoop.yaml", [], method="csaot-gt"
        )
        assert g.methods == ["csaot-gt"] and g.experiment == "ablations-csaot-gt-SimpleLoop"
        cfg = cell_config(g, "csaot-gt", "SimpleLoop", 0, 1.0, None)
        assert cfg.agents.method == "csaot-gt"
        assert switches(cfg) == {k: k != switch for k in switches(cfg)}, variant
