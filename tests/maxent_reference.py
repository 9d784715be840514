"""Brute-force maximum causal entropy IRL on an explicitly built joint MDP (tests only).

Why it is trustworthy: it is the textbook algorithm with nothing clever in it.  Joint states are
enumerated with ``itertools.product`` (arm 0 most significant, the library's order), joint actions
with ``itertools.combinations``, and for each joint action the full ``M^N x M^N`` transition matrix
is filled entry by entry as a product of per-arm probabilities.  Soft value iteration, the policy,
the visitation frequencies and the feature counts are plain loops over steps, states and actions,
in float64 NumPy.  It shares no code with `bayes_rmab.baseline.maxent` (which never builds these matrices).

Horizon convention (the same as the library's): decision steps ``h = 0 .. H-1``, reward of every
observed state ``s_h`` discounted by ``gamma^h``, ``V_H = 0``, counts of ``s_0 .. s_{H-1}``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def joint_states(n_arms: int, n_states: int) -> list[tuple[int, ...]]:
    return list(itertools.product(range(n_states), repeat=n_arms))


def joint_actions(n_arms: int, budget: int, at_most: bool = False) -> list[tuple[int, ...]]:
    sizes = range(budget + 1) if at_most else [budget]
    actions = []
    for size in sizes:
        for pulled in itertools.combinations(range(n_arms), size):
            actions.append(tuple(1 if arm in pulled else 0 for arm in range(n_arms)))
    return actions


def joint_transitions(transitions: np.ndarray, actions) -> np.ndarray:
    """Explicit ``P[A, s, s']`` for every joint action ``A``: (C, M^N, M^N)."""
    n_arms, n_states = transitions.shape[:2]
    states = joint_states(n_arms, n_states)
    matrix = np.zeros((len(actions), len(states), len(states)))
    for a, action in enumerate(actions):
        for s, state in enumerate(states):
            for t, nxt in enumerate(states):
                probability = 1.0
                for arm in range(n_arms):
                    probability *= transitions[arm, state[arm], action[arm], nxt[arm]]
                matrix[a, s, t] = probability
    return matrix


def joint_rewards(rewards: np.ndarray) -> np.ndarray:
    n_arms, n_states = rewards.shape
    states = joint_states(n_arms, n_states)
    return np.array([sum(rewards[arm, state[arm]] for arm in range(n_arms)) for state in states])


def soft_value_iteration(matrix: np.ndarray, reward: np.ndarray, horizon: int, discount: float):
    """Returns values (H, S) and policy (H, S, C)."""
    n_actions, n_joint, _ = matrix.shape
    values = np.zeros((horizon + 1, n_joint))
    policy = np.zeros((horizon, n_joint, n_actions))
    for h in reversed(range(horizon)):
        for s in range(n_joint):
            q = np.zeros(n_actions)
            for a in range(n_actions):
                q[a] = reward[s] + discount * sum(matrix[a, s, t] * values[h + 1, t] for t in range(n_joint))
            top = q.max()
            values[h, s] = top + math.log(sum(math.exp(x - top) for x in q))
            for a in range(n_actions):
                policy[h, s, a] = math.exp(q[a] - values[h, s])
    return values[:horizon], policy


def visitation(matrix: np.ndarray, policy: np.ndarray, start: np.ndarray) -> np.ndarray:
    """D_0 .. D_{H-1}: (H, S)."""
    horizon, n_joint, n_actions = policy.shape
    frequencies = np.zeros((horizon, n_joint))
    frequencies[0] = start
    for h in range(horizon - 1):
        for s in range(n_joint):
            for a in range(n_actions):
                for t in range(n_joint):
                    frequencies[h + 1, t] += frequencies[h, s] * policy[h, s, a] * matrix[a, s, t]
    return frequencies


def feature_counts(frequencies: np.ndarray, n_arms: int, n_states: int, discount: float) -> np.ndarray:
    counts = np.zeros((n_arms, n_states))
    for h, distribution in enumerate(frequencies):
        for s, state in enumerate(joint_states(n_arms, n_states)):
            for arm in range(n_arms):
                counts[arm, state[arm]] += discount**h * distribution[s]
    return counts


def empirical(states: np.ndarray, n_states: int, discount: float):
    """Start distribution (S,) and feature counts (N, M) of trajectories states (J, H, N), by loops."""
    n_trajectories, horizon, n_arms = states.shape
    index = {state: k for k, state in enumerate(joint_states(n_arms, n_states))}
    start = np.zeros(n_states**n_arms)
    counts = np.zeros((n_arms, n_states))
    for j in range(n_trajectories):
        start[index[tuple(int(x) for x in states[j, 0])]] += 1 / n_trajectories
        for h in range(horizon):
            for arm in range(n_arms):
                counts[arm, states[j, h, arm]] += discount**h / n_trajectories
    return start, counts


def solve(transitions, rewards, budget, horizon, discount, start, empirical_counts, at_most=False) -> dict:
    """Everything the library computes, by brute force."""
    transitions = np.asarray(transitions, np.float64)
    rewards = np.asarray(rewards, np.float64)
    n_arms, n_states = rewards.shape
    actions = joint_actions(n_arms, budget, at_most)
    matrix = joint_transitions(transitions, actions)
    values, policy = soft_value_iteration(matrix, joint_rewards(rewards), horizon, discount)
    frequencies = visitation(matrix, policy, np.asarray(start, np.float64))
    expected = feature_counts(frequencies, n_arms, n_states, discount)
    objective = float(np.sum(rewards * empirical_counts) - np.dot(start, values[0]))
    return {
        "actions": actions,
        "values": values,
        "policy": policy,
        "visitation": frequencies,
        "expected_counts": expected,
        "gradient": np.asarray(empirical_counts) - expected,
        "objective": objective,
    }


def sample_states(transitions, policy, actions, start_states, rng) -> np.ndarray:
    """Roll out the joint soft policy (H, S, C) from given start states (J, N): states (J, H, N).

    Each arm moves independently given the joint action, with its own transition row.
    """
    transitions = np.asarray(transitions)
    horizon = policy.shape[0]
    n_trajectories, n_arms = start_states.shape
    n_states = transitions.shape[1]
    actions = np.asarray(actions)
    states = np.zeros((n_trajectories, horizon, n_arms), np.int64)
    states[:, 0] = start_states
    radix = n_states ** np.arange(n_arms - 1, -1, -1)
    for h in range(horizon - 1):
        joint = states[:, h] @ radix
        cumulative = np.cumsum(policy[h, joint], axis=1)
        chosen = (rng.random((n_trajectories, 1)) > cumulative).sum(1)
        chosen = np.minimum(chosen, len(actions) - 1)
        pulls = actions[chosen]  # (J, N)
        for arm in range(n_arms):
            rows = transitions[arm, states[:, h, arm], pulls[:, arm]]  # (J, M)
            u = rng.random((n_trajectories, 1))
            states[:, h + 1, arm] = np.minimum((u > np.cumsum(rows, axis=1)).sum(1), n_states - 1)
    return states
