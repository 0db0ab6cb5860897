"""Writing report files: the parent directory is created, and a failure is one clear line.

Every command that writes a file (`-o/--output`, `--junit`, `--repair`, `--out-dir`,
`$GITHUB_STEP_SUMMARY`) goes through here, so a path in a missing directory works as it does for
`run --output`, and an unwritable one is exit code 2 with the reason, never a traceback.
"""

from __future__ import annotations

from pathlib import Path

from evalharness.errors import EvalHarnessError


def ensure_dir(directory: Path, what: str = "output directory") -> Path:
    """Create `directory` (and its parents) if needed; EvalHarnessError if that is impossible."""
    directory = directory if str(directory) else Path(".")
    if directory.exists() and not directory.is_dir():
        raise EvalHarnessError(f"cannot create {what} {directory}: a file of that name exists")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise EvalHarnessError(f"cannot create {what} {directory}: {exc.strerror}") from None
    return directory


def write_text(path: Path, text: str, append: bool = False, what: str = "output file") -> None:
    """Write (or append) `text` to `path`, creating its directory first."""
    if path.is_dir():
        raise EvalHarnessError(f"{what} {path} is a directory")
    ensure_dir(path.parent)
    try:
        with open(path, "a" if append else "w", encoding="utf-8") as fh:
            fh.write(text)
    except OSError as exc:
        raise EvalHarnessError(f"cannot write {what} {path}: {exc.strerror}") from None
