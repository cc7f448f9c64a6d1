"""The PettingZoo host's checks of an environment (``python/clustercomm/host.py``): what the
learners cannot take is refused with a message that says what and why. Needs numpy,
gymnasium and pettingzoo; ``tests/tests/pettingzoo_host.rs`` runs it in the test suite.
"""

import os
import subprocess
import sys
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import bad_envs  # noqa: E402
from clustercomm import host  # noqa: E402


class Describe(unittest.TestCase):
    def refused(self, env, *words):
        with self.assertRaises(host.HostError) as e:
            host.describe(env)
        for w in words:
            self.assertIn(w, str(e.exception))

    def test_a_discrete_vector_env_is_described_per_agent(self):
        d = host.describe(bad_envs.Base())
        self.assertEqual(
            d,
            [
                {"name": "a", "obs_dim": 3, "actions": 2, "noop_action": 0},
                {"name": "b", "obs_dim": 3, "actions": 2, "noop_action": 0},
            ],
        )

    def test_a_grid_observation_is_flattened(self):
        self.assertEqual(host.describe(bad_envs.Grid())[0]["obs_dim"], 18)

    def test_continuous_actions_are_refused(self):
        self.refused(bad_envs.Continuous(), "not Discrete", "continuous_actions=False")

    def test_a_dict_observation_is_refused(self):
        self.refused(bad_envs.DictObs(), "not a Box")

    def test_agents_that_change_between_reset_and_step_are_refused(self):
        c = host.Copy(bad_envs.Stranger(), ["a", "b"], [3, 3], 0)
        c.reset()
        with self.assertRaises(host.HostError) as e:
            c.step([0, 0], 0)
        self.assertIn("not in possible_agents", str(e.exception))

    def test_an_observation_of_another_length_is_refused(self):
        c = host.Copy(bad_envs.WrongLength(), ["a", "b"], [3, 3], 0)
        with self.assertRaises(host.HostError) as e:
            c.reset()
        self.assertIn("5 values", str(e.exception))

    def test_a_bad_target_says_how_to_write_one(self):
        for target, words in [
            ("nocolon", "MODULE:FACTORY"),
            ("no_such_module_x:make", "cannot import"),
            ("bad_envs:Missing", "has no"),
        ]:
            with self.assertRaises(host.HostError) as e:
                host.load_factory(target)
            self.assertIn(words, str(e.exception))

    def test_describe_on_the_command_line_prints_json_or_a_clear_error(self):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.dirname(HERE), HERE]))
        run = lambda t: subprocess.run(  # noqa: E731
            [sys.executable, "-m", "clustercomm.host", "describe", "--env", t],
            capture_output=True, text=True, env=env,
        )
        ok = run("bad_envs:Base")
        self.assertEqual(ok.returncode, 0, ok.stderr)
        self.assertIn('"obs_dim": 3', ok.stdout)
        bad = run("bad_envs:Continuous")
        self.assertEqual(bad.returncode, 2)
        self.assertIn("not Discrete", bad.stderr)


if __name__ == "__main__":
    unittest.main()
