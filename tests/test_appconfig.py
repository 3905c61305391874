"""Config reloads (SIGHUP): what each process takes over live, and what it says."""

from __future__ import annotations

from sonqld.appconfig import CONFIG_DIR, Change, live_update, load


def test_the_daemon_takes_over_a_behaviours_live_setting_even_where_the_file_had_none() -> None:
    old = load(CONFIG_DIR / "uris-yaw.toml")  # no [task.reward]: the defaults, good = 0.2
    new = load(CONFIG_DIR / "uris-yaw.toml", {"task": {"reward": {"good": 0.25}}})
    merged, applied, ignored = live_update(old, new, old.behaviour())
    assert applied == [Change("task.reward.good", 0.2, 0.25)] and ignored == []
    assert merged.behaviour().settings.reward.good == 0.25
    assert str(applied[0]) == "task.reward.good: 0.2 -> 0.25"


def test_the_daemon_says_what_needs_a_restart() -> None:
    old = load(CONFIG_DIR / "uris-yaw.toml")
    data = old.model_dump(mode="json")
    data["dofs"]["yaw"]["learning"]["epsilon"] = 0.05
    data["dofs"]["yaw"]["learning"]["gamma"] = 0.8
    data["task"]["lost"]["search"] = False
    new = type(old).model_validate(data)
    merged, applied, ignored = live_update(old, new, old.behaviour())
    assert applied == [Change("dofs.yaw.learning.epsilon", 0.3, 0.05)]
    assert ignored == ["dofs.yaw.learning.gamma", "task.lost.search"]
    assert merged.dof("yaw").learning.epsilon == 0.05 and merged.dof("yaw").learning.gamma == 0.9


def test_the_learner_leaves_the_daemons_tables_alone() -> None:
    old = load(CONFIG_DIR / "uris-yaw.toml")
    data = old.model_dump(mode="json")
    data["dofs"]["yaw"]["learning"]["gamma"] = 0.8
    data["daemon"]["seed"] = 7
    data["learner"]["publish_period"] = 0.5
    data["learner"]["seed"] = 3
    merged, applied, ignored = live_update(old, type(old).model_validate(data))
    assert applied == [Change("learner.publish_period", 0.1, 0.5)]
    assert ignored == ["learner.seed"] and merged.learner.publish_period == 0.5
