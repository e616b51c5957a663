"""Closed-loop execution (ace_tasks.closed_loop): the loop itself, with planners of known quality."""

import numpy as np
import pytest

from ace_tasks.closed_loop import (
    RoadmapPlanner,
    Trial,
    budget_curve,
    diagnostics,
    oracle_planner,
    run_trial,
    stop_counts,
    success_rate,
    true_plan,
)
from configs.schema import SimConfig
from sim.task import TASKS, get_task

SIM = SimConfig(image_size=32)


def test_true_plan_on_a_hand_made_table():
    table = np.array([[1, -1], [-1, 2], [0, -1]])  # 0 -a0-> 1 -a1-> 2 -a0-> 0
    assert true_plan(table, 0, 2) == [0, 1]
    assert true_plan(table, 2, 1) == [0, 0]
    assert true_plan(table, 1, 1) == []
    assert true_plan(np.array([[-1], [-1]]), 0, 1) is None


@pytest.mark.parametrize("name", TASKS)
def test_the_oracle_planner_succeeds_every_time(name):
    task = get_task(name, SIM)
    table = task.transition_table()
    env = task.make_env()
    rng = np.random.default_rng(3)
    if (protocol := task.goal_protocol()) is not None:  # folding's protocol, 2 trials a goal
        cases = [(protocol[0], g) for g in protocol[1] for _ in range(2)]
    else:
        cases = [tuple(int(v) for v in rng.choice(task.n_states, 2, replace=False)) for _ in range(15)]
    trials = []
    for i, (start, goal) in enumerate(cases):
        goal_obs = task.observe(goal, np.random.default_rng(100 + i))
        trials.append(run_trial(env, oracle_planner(table, env, goal), start, goal, goal_obs, max_steps=12, seed=i))
    assert success_rate(trials) == 100.0
    assert stop_counts(trials)["at goal"] == len(trials)
    assert all(all(t.valid) and len(t.actions) == len(true_plan(table, t.start, t.goal)) for t in trials)
    how = diagnostics(trials, table, 12)  # the oracle is the curve of the shortest true plans
    assert how["curve"] == pytest.approx(how["optimal_curve"]) and how["success_path_weighted"] == 100.0
    assert how["pct_left_goal"] == how["pct_revisit"] == how["mean_extra_actions"] == 0.0


class _ScriptedEnv:
    """A 3-state chain 0 - 1 - 2 (action 0 moves right, 1 left); observations are the state as an image."""

    def __init__(self):
        self.state_index = 0

    def _obs(self):
        return np.full((2, 2, 3), self.state_index, np.uint8)

    def reset(self, seed=None, options=None):
        self.state_index = options["state"]
        return self._obs(), {"state_index": self.state_index}

    def step(self, u):
        valid = (u == 0 and self.state_index < 2) or (u == 1 and self.state_index > 0)  # 1 moves left
        self.state_index += int(valid) * (1 if u == 0 else -1)
        return self._obs(), 0.0, False, False, {"state_index": self.state_index, "valid": valid}


def test_stops_and_step_limit():
    env = _ScriptedEnv()
    goal = np.full((2, 2, 3), 2, np.uint8)
    assert run_trial(env, lambda o, g: None, 0, 2, goal, 5, 0).stop == "no plan"
    wrong = run_trial(env, lambda o, g: [1], 0, 2, goal, 3, 0)  # an invalid action, over and over
    assert wrong == Trial(0, 2, 0, (1, 1, 1), (False, False, False), "step limit", (0, 0, 0)) and not wrong.success
    assert run_trial(env, lambda o, g: [-1], 0, 2, goal, 3, 0).stop == "no action"


def test_roadmap_planner_replans_from_what_it_sees():
    from ace_tasks.roadmap import build_roadmap

    # latents: the observation's value on a line; nodes 0 - 1 - 2 from two action pairs with code (0, 0, 1, 0)
    points = np.array([[0.0], [1.0], [1.0], [2.0]])
    code = (0, 0, 1, 0)
    roadmap = build_roadmap(points, np.array([0, 1, 1, 2]), np.array([True, True]), np.array([code, code]), eps=0.5)
    planner = RoadmapPlanner(roadmap, encode=lambda imgs: imgs[:, 0, 0, :1].astype(float),
                             action_of_code=lambda c: 0 if tuple(c) == code else None)
    trial = run_trial(_ScriptedEnv(), planner, 0, 2, np.full((2, 2, 3), 2, np.uint8), 5, 0)
    assert trial.success and trial.actions == (0, 0) and trial.stop == "at goal"


def _split_state_roadmap(b_prime: float = 1.4):
    """State 1 split over two nodes: B (latent 1.0) and B' (1.4), which only has an edge to A (0.0).

    Pairs: A -right-> B, B -right-> C (2.0), B' -left-> A. The robot's observations of state 1
    land on B' (latent ``b_prime``; 1.4 is 0.4 from B, within epsilon 0.5)."""
    from ace_tasks.roadmap import build_roadmap

    right, left = (0, 0, 1, 0), (1, 0, 0, 0)
    points = np.array([[0.0], [1.0], [1.0], [2.0], [b_prime], [0.0]])
    roadmap = build_roadmap(points, np.array([0, 1, 1, 2, 3, 0]), np.array([True, True, True]),
                            np.array([right, right, left]), eps=0.5)
    latent = {0: 0.0, 1: b_prime, 2: 2.0}
    encode = lambda imgs: np.array([[latent[int(v)]] for v in imgs[:, 0, 0, 0]])  # noqa: E731
    action_of_code = {right: 0, left: 1}.get
    return roadmap, encode, lambda c: action_of_code(tuple(c))


def test_replanning_at_every_step_oscillates_where_a_state_is_split_and_keeping_the_plan_does_not():
    roadmap, encode, action_of_code = _split_state_roadmap()
    goal = np.full((2, 2, 3), 2, np.uint8)
    every = run_trial(_ScriptedEnv(), RoadmapPlanner(roadmap, encode, action_of_code, "every_step"), 0, 2, goal, 6, 0)
    # at state 1 it sees B', whose shortest path to C goes back through A: right, left, right, ...
    assert every.actions == (0, 1, 0, 1, 0, 1) and every.stop == "step limit" and not every.success
    keep = run_trial(_ScriptedEnv(), RoadmapPlanner(roadmap, encode, action_of_code, "on_deviation"), 0, 2, goal, 6, 0)
    # B' is within epsilon of B, the node the plan A -> B -> C expected: it goes on to C and stops there
    assert keep.actions == (0, 0) and keep.stop == "at goal" and keep.success


def test_a_goal_state_split_over_two_nodes_is_recognised_by_its_latent():
    """The goal image lands on C (2.0); the robot's observations of state 2 on C' (2.4, within
    epsilon 0.5 of C), whose only edge goes back to B. Pairs: A -right-> B, B -right-> C, C' -left-> B."""
    from ace_tasks.roadmap import build_roadmap

    right, left = (0, 0, 1, 0), (1, 0, 0, 0)
    points = np.array([[0.0], [1.0], [1.0], [2.0], [2.4], [1.0]])
    roadmap = build_roadmap(points, np.array([0, 1, 1, 2, 3, 1]), np.array([True, True, True]),
                            np.array([right, right, left]), eps=0.5)
    latent = {0: 0.0, 1: 1.0, 2: 2.4}
    encode = lambda imgs: np.array([[2.0 if img[0, 0, 1] == 9 else latent[int(img[0, 0, 0])]] for img in imgs])  # noqa: E731
    action_of_code = lambda c: {right: 0, left: 1}.get(tuple(c))  # noqa: E731
    goal = np.full((2, 2, 3), 2, np.uint8)
    goal[..., 1] = 9  # another picture of state 2
    by_node = RoadmapPlanner(roadmap, encode, action_of_code, "every_step", at_goal="node")
    # at state 2 it sees C', not C, and plans C' -> B -> C: left, right, left, ... away from the goal
    trial = run_trial(_ScriptedEnv(), by_node, 0, 2, goal, 5, 0)
    assert trial.actions == (0, 0, 1, 0, 1) and trial.stop == "step limit" and not trial.success
    by_latent = RoadmapPlanner(roadmap, encode, action_of_code, "every_step", at_goal="latent")
    trial = run_trial(_ScriptedEnv(), by_latent, 0, 2, goal, 5, 0)
    assert trial.actions == (0, 0) and trial.stop == "at goal" and trial.success
    assert by_latent(np.full((2, 2, 3), 1, np.uint8), goal) == [0]  # 1.0 is 1.0 from the goal: not there yet
    # a trial cut at k actions is the first k actions of the longer one: the budget curve's premise
    long = run_trial(_ScriptedEnv(), by_node, 0, 2, goal, 5, 0)
    assert long.states == (1, 2, 1, 2, 1)
    curve = budget_curve([long], 5)
    for k in range(1, 6):
        assert run_trial(_ScriptedEnv(), by_node, 0, 2, goal, k, 0).success == (curve[k] == 100.0)
    assert curve == [0.0, 0.0, 100.0, 0.0, 100.0, 0.0]
    assert diagnostics([long], CHAIN, 5)["pct_left_goal"] == 100.0
    with pytest.raises(ValueError, match="at_goal"):
        RoadmapPlanner(roadmap, encode, action_of_code, at_goal="close")


def test_a_kept_plan_is_dropped_when_the_observation_leaves_it_and_at_a_new_trial():
    roadmap, encode, action_of_code = _split_state_roadmap()
    planner = RoadmapPlanner(roadmap, encode, action_of_code, "on_deviation")
    obs = lambda s: np.full((2, 2, 3), s, np.uint8)  # noqa: E731
    assert planner(obs(0), obs(2)) == [0, 0]  # A -> B -> C
    assert planner(obs(1), obs(2)) == [0]  # on the plan (within epsilon of B): its rest
    assert planner(obs(0), obs(2)) == [0, 0]  # back at A, which is off the rest of the plan: planned afresh
    assert planner(obs(1), obs(0)) == [1]  # another goal: planned afresh (B' -> A)
    planner.reset()
    assert planner._path == [] and planner(obs(2), obs(2)) == []
    with pytest.raises(ValueError, match="replan"):
        RoadmapPlanner(roadmap, encode, action_of_code, "sometimes")


CHAIN = np.array([[1, -1], [2, 0], [-1, 1]])  # _ScriptedEnv's chain 0 - 1 - 2: action 0 right, 1 left


def test_how_trials_went_on_hand_made_trials():
    straight = Trial(0, 2, 2, (0, 0), (True, True), "at goal", (1, 2))  # optimal
    away = Trial(0, 2, 0, (0, 0, 1, 1), (True,) * 4, "step limit", (1, 2, 1, 0))  # reached the goal, walked away
    detour = Trial(0, 1, 1, (0, 0, 1), (True,) * 3, "at goal", (1, 2, 1))  # 3 actions where 1 would do
    trials = [straight, away, detour]
    assert budget_curve(trials, 4) == pytest.approx([0.0, 100 / 3, 200 / 3, 200 / 3, 200 / 3])
    how = diagnostics(trials, CHAIN, 4)
    assert how["curve"] == budget_curve(trials, 4)
    assert how["optimal_curve"] == pytest.approx([0.0, 100 / 3, 100.0, 100.0, 100.0])  # shortest plans 2, 2, 1
    assert how["success_path_weighted"] == pytest.approx(100 * (1 + 0 + 1 / 3) / 3)  # SPL
    assert how["pct_left_goal"] == pytest.approx(100 / 3)
    assert how["pct_revisit"] == pytest.approx(200 / 3)  # away and detour come back to state 1
    assert how["pct_reachable"] == 100.0 and diagnostics(trials, CHAIN, 1)["pct_reachable"] == pytest.approx(100 / 3)
    assert how["mean_extra_actions"] == 1.0  # successes: 0 and 2 extra
    stuck = Trial(0, 2, 0, (1, 1), (False, False), "step limit", (0, 0))  # invalid actions do not make a loop
    assert diagnostics([stuck], CHAIN, 2)["pct_revisit"] == 0.0
    assert diagnostics([], CHAIN, 2) == {"success_path_weighted": 0.0, "pct_left_goal": 0.0, "pct_revisit": 0.0,
                                         "pct_reachable": 0.0, "mean_extra_actions": 0.0, "curve": [0.0] * 3,
                                         "optimal_curve": [0.0] * 3}


def test_carrying_the_plan_to_its_end_ignores_a_state_seen_far_from_its_node():
    """State 1's observations land on B' (latent 5.0), far from B (1.0) and outside epsilon."""
    roadmap, encode, action_of_code = _split_state_roadmap(b_prime=5.0)
    goal = np.full((2, 2, 3), 2, np.uint8)
    seen = run_trial(_ScriptedEnv(), RoadmapPlanner(roadmap, encode, action_of_code, "on_deviation"), 0, 2, goal, 6, 0)
    assert seen.actions == (0, 1, 0, 1, 0, 1) and not seen.success  # B' -> A -> B -> C, again and again
    kept = run_trial(_ScriptedEnv(), RoadmapPlanner(roadmap, encode, action_of_code, "at_end"), 0, 2, goal, 6, 0)
    assert kept.actions == (0, 0) and kept.stop == "at goal" and kept.success


def test_carrying_the_plan_to_its_end_plans_afresh_when_it_ends_short_of_the_goal():
    """An edge A -> C whose action (right) only reaches state 1: the plan ends at B, not C."""
    from ace_tasks.roadmap import build_roadmap

    right = (0, 0, 1, 0)
    points = np.array([[0.0], [2.0], [1.0], [2.0]])
    roadmap = build_roadmap(points, np.array([0, 2, 1, 2]), np.array([True, True]), np.array([right, right]), eps=0.5)
    planner = RoadmapPlanner(roadmap, lambda imgs: imgs[:, 0, 0, :1].astype(float), lambda c: 0, "at_end")
    obs = lambda s: np.full((2, 2, 3), s, np.uint8)  # noqa: E731
    assert planner(obs(0), obs(2)) == [0]  # A -> C in one action
    assert planner(obs(1), obs(2)) == [0] and planner._path == [1, 2]  # done, at B: planned afresh, B -> C
    assert planner(obs(2), obs(2)) == []  # the plan's end, at the goal
