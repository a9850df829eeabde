"""The tests' seeded random instances live in the package (the quality benchmark uses them too)."""

from jaxseq._random_instances import benchmark_instance, low_near_instance, random_instance, write_instance  # noqa: F401

# One box 6 m behind the robot, beyond its reach and every test instance's tasks: a scene of one
# box that changes no verdict.  The out-of-reach tests add it so that their window grid runs the
# collision kernel of test_cli.py's everything-collides instance (one box), compiled once for all.
FAR_BOX = {"boxes": [{"name": "far", "pos": [-6.0, 0.0, 0.5], "half_size": [0.1, 0.1, 0.1]}]}
