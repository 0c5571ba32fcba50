"""The task suites, by name. Each module defines ``SUITE`` (an `envs.suites.base.SuiteSpec`)."""

from envs.suites import goal, long, spatial
from envs.suites import object as object_suite

SUITES = {"spatial": spatial.SUITE, "object": object_suite.SUITE, "goal": goal.SUITE, "long": long.SUITE}
