"""Developer sessions: `nox -s tests`, `nox -s lint`, `nox -s typecheck`, `nox -s bench`,
`nox -s mutants`."""

import nox

nox.options.sessions = ["lint", "typecheck", "tests"]
TEST_PLUGIN = "tests/plugins/evalharness-testplugin"
TEST_INSTALL = (  # what the test suite needs (the README's test command installs the same)
    "torch==2.13.0",
    "-e",
    ".[metaworld,robosuite,learned,plot,replay,ray,test]",
    "-e",
    TEST_PLUGIN,
)


@nox.session
def tests(session: nox.Session) -> None:
    """The test suite on real simulators (what CI runs)."""
    session.install(*TEST_INSTALL)
    session.run("npm", "ci", "--silent", "--prefix", "tests/node", external=True)
    session.run("npm", "ci", "--silent", "--prefix", "tests/node/foxglove3d", external=True)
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


@nox.session
def mutants(session: nox.Session) -> None:
    """Mutation testing (mutmut) of the statistics: the modules and tests of [tool.mutmut] in
    pyproject.toml; prints the score per module and lists the survivors. Not run in CI: all
    4,400 mutants take several hours on 2 cores; `nox -s mutants -- "*__mutmut_*8"` runs one
    in ten (every mutant whose number ends in 8) and scores those."""
    session.install(*TEST_INSTALL, "mutmut==3.8.1")
    session.run("mutmut", "run", "--max-children", "2", *session.posargs)
    session.run("python", "tests/mutation_score.py", *session.posargs)
