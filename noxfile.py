"""Developer sessions: `nox -s tests`, `nox -s lint`, `nox -s typecheck`, `nox -s bench`."""

import nox

nox.options.sessions = ["lint", "typecheck", "tests"]
TEST_PLUGIN = "tests/plugins/evalharness-testplugin"


@nox.session
def tests(session: nox.Session) -> None:
    """The test suite on real simulators (what CI runs)."""
    session.install(
        "torch==2.13.0",
        "-e",
        ".[metaworld,robosuite,learned,plot,replay,ray,test]",
        "-e",
        TEST_PLUGIN,
    )
    session.run("npm", "ci", "--silent", "--prefix", "tests/node", external=True)
    session.run("evalharness", "runtime", "install", "libero")
    session.run("python", "-m", "pytest", "-q", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    session.install("ruff")
    session.run("ruff", "check", "evalharness", "tests", "examples", "noxfile.py")
    session.run("ruff", "format", "--check", "evalharness", "tests", "examples", "noxfile.py")


@nox.session
def typecheck(session: nox.Session) -> None:
    session.install("-e", ".[metaworld]", "mypy", "pandas-stubs")
    session.run("mypy")


@nox.session
def bench(session: nox.Session) -> None:
    """Throughput ratios measured side by side (not timed unit tests)."""
    session.install("torch==2.13.0", "-e", ".[metaworld,learned,ray]")
    session.run("python", "tests/benchmarks/bench_throughput.py", *session.posargs)
    session.run("python", "tests/benchmarks/bench_service.py")
    session.run("python", "tests/benchmarks/bench_sequential.py")
    session.run("python", "tests/benchmarks/bench_read.py")
    session.run("python", "tests/benchmarks/bench_ray.py")
    session.run("evalharness", "runtime", "install", "libero")
    session.run("python", "tests/benchmarks/bench_libero.py")
