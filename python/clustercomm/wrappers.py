"""Wrappers that make a PettingZoo environment a test of our channel.

``speaker_listener_masked(**kwargs)``: mpe2's ``simple_speaker_listener_v4`` with
discrete actions whose listener no longer sees the env's own speaker channel (the last
three values of its observation, the speaker's last communication action): the listener
observes its velocity and the three landmarks' relative positions (8 values), and the
only way for the speaker's knowledge of the goal landmark to reach it is the agents'
messages. Use as ``--env pettingzoo:clustercomm.wrappers:speaker_listener_masked``;
NoComm on ``mpe2.simple_speaker_listener_v4:parallel_env`` (with
``--env-kwargs '{"continuous_actions": false}'``) is the reference with the env's channel.
"""

import functools


class _Masked:
    """The ParallelEnv ``env`` with the listener's last ``drop`` observation values cut."""

    def __init__(self, env, listener, drop):
        from gymnasium import spaces

        self.env, self.listener, self.drop = env, listener, drop
        box = env.observation_space(listener)
        self._listener_space = spaces.Box(
            box.low[:-drop], box.high[:-drop], (box.shape[0] - drop,), box.dtype
        )
        self.possible_agents = env.possible_agents
        self.metadata = getattr(env, "metadata", {})

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def agents(self):
        return self.env.agents

    @functools.lru_cache(maxsize=None)  # noqa: B019 - one wrapper per env copy
    def observation_space(self, agent):
        return self._listener_space if agent == self.listener else self.env.observation_space(agent)

    def action_space(self, agent):
        return self.env.action_space(agent)

    def _cut(self, obs):
        if self.listener in obs:
            obs = dict(obs)
            obs[self.listener] = obs[self.listener][: -self.drop]
        return obs

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return self._cut(obs), infos

    def step(self, actions):
        obs, *rest = self.env.step(actions)
        return (self._cut(obs), *rest)


def speaker_listener_masked(**kwargs):
    """mpe2's speaker-listener, discrete actions, the env's speaker channel removed."""
    from mpe2 import simple_speaker_listener_v4

    kwargs.setdefault("continuous_actions", False)
    return _Masked(simple_speaker_listener_v4.parallel_env(**kwargs), "listener_0", 3)
