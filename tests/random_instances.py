"""The tests' seeded random instances live in the package (the quality benchmark uses them too)."""

from jaxseq._random_instances import benchmark_instance, low_near_instance, random_instance, write_instance  # noqa: F401
