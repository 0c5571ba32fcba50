"""The task suites, by name. Each module defines ``SUITE`` (an `envs.suites.base.SuiteSpec`)."""

from envs.suites import goal, long
from envs.suites import object as object_suite
from envs.suites import spatial

SUITES = {"spatial": spatial.SUITE, "object": object_suite.SUITE, "goal": goal.SUITE, "long": long.SUITE}
