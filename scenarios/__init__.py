"""The built-in scenario files, installed as the package evalharness.scenarios_data."""
