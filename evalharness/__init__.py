"""evalharness: statistically rigorous evaluation of robot manipulation policies.

Importing this package is cheap: simulators, torch and the statistics stack are imported only by
the modules that need them.
"""

__version__ = "0.1.0"
SCHEMA_VERSION = 2

__all__ = ["SCHEMA_VERSION", "__version__"]
