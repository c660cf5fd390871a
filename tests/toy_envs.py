"""Toy envs that fail on purpose, for the rollout workers' tests. Their factories live here, not in a test module:
a spawned worker imports the module that defines its factory, and this one imports neither torch nor pytest, so a
worker starts in about a second instead of several."""

from __future__ import annotations

import time

from marl_hss_sumo.marl.toy_env import CueMatchEnv


class _OptionsEnv(CueMatchEnv):
    """Reports whether reset() received an ``fcd_file`` option."""

    def reset(self, seed=None, options=None):
        self._got_fcd = float(bool(options and "fcd_file" in options))
        return super().reset(seed=seed, options=options)

    def episode_metrics(self) -> dict[str, float]:
        return {**super().episode_metrics(), "got_fcd": self._got_fcd}


def make_options_env() -> CueMatchEnv:
    return _OptionsEnv()


class _FailingEnv(CueMatchEnv):
    def reset(self, seed=None, options=None):
        if seed == 3:
            raise RuntimeError("boom at seed 3")
        return super().reset(seed=seed, options=options)


def make_failing_env() -> CueMatchEnv:
    return _FailingEnv()


HANG_S = (
    3600.0  # the hanging worker's hang: far beyond any timeout below, so only the timeout can end the batch
)


class _HangingEnv(CueMatchEnv):
    def reset(self, seed=None, options=None):
        if seed == 3:
            time.sleep(HANG_S)
        return super().reset(seed=seed, options=options)


def make_hanging_env() -> CueMatchEnv:
    return _HangingEnv()


class _InterruptingEnv(CueMatchEnv):
    """Simulates Ctrl-C in the middle of the third batch (episode 20)."""

    def reset(self, seed=None, options=None):
        if seed == 20:
            raise KeyboardInterrupt
        return super().reset(seed=seed, options=options)


def make_interrupting_env() -> CueMatchEnv:
    return _InterruptingEnv()


class _NanRewardEnv(CueMatchEnv):
    def step(self, actions):
        obs, rewards, terminations, truncations, infos = super().step(actions)
        return obs, {a: float("nan") for a in rewards}, terminations, truncations, infos


def make_nan_reward_env() -> CueMatchEnv:
    return _NanRewardEnv()
