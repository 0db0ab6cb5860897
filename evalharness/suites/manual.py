"""The `manual` adapter: real-robot trials that an operator runs and records with
`evalharness record` (see `evalharness.manual`). It has no simulator: `evalharness run` refuses
it, and its options are the recording's."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from evalharness.errors import EvalHarnessError

OPTIONS = {"stages", "policies", "robot", "scenes", "grid"}


class ManualSuite:
    adapter = "manual"

    def available_tasks(self) -> list[str]:
        return []

    def make_env(self, task: str, options: Mapping[str, Any]) -> Any:
        raise EvalHarnessError(
            "a manual (real-robot) scenario is recorded with `evalharness record`, not run"
        )

    def versions(self) -> dict[str, str]:
        return {}
