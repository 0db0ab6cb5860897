"""The policy service on a Ray cluster (`--policy-service` with `--executor ray`): the policy
built once in an actor (on a node with `--policy-gpus` GPUs), served to the simulator actors by
the same PolicyServer and protocol as locally, on the node's address with a fresh token."""

from __future__ import annotations

import threading
from typing import Any

from evalharness.errors import EvalHarnessError
from evalharness.executors.ray import START_TIMEOUT, RayExecutor, ray_error_cause


class PolicyServiceActor:
    """The policy service as a Ray actor (`--policy-service` with `--executor ray`): the policy
    is built once, on a node with `--policy-gpus` GPUs, and served to the simulator actors by the
    same PolicyServer and protocol as locally, on the node's address with a fresh token."""

    def __init__(
        self,
        spec: str,
        checkpoint: str | None,
        args: dict[str, Any],
        token: str,
        max_batch: int,
        max_wait_ms: float,
    ) -> None:
        import asyncio

        import ray

        from evalharness.policies.loader import build_policy, policy_identity
        from evalharness.service.server import PolicyServer

        policy = build_policy(spec, checkpoint, args)
        identity = policy_identity(spec, checkpoint, args)
        self.server = PolicyServer(policy, identity, token, max_batch, max_wait_ms)
        host = ray.util.get_node_ip_address()
        bound: list[int] = []
        started = threading.Event()

        def ready(port: int) -> None:
            bound.append(port)
            started.set()

        def serve() -> None:
            try:
                asyncio.run(self.server.serve_forever(host, 0, ready))
            finally:
                started.set()

        threading.Thread(target=serve, daemon=True, name="policy-service").start()
        started.wait()
        if not bound:
            raise RuntimeError(f"the policy service could not listen on {host}")
        self.url = f"{host}:{bound[0]}"

    def address(self) -> str:
        return self.url


class RayService:
    """The driver's handle on a PolicyServiceActor: the interface of service.local.LocalService
    (spec, token, wait_ready, stop)."""

    def __init__(self, ray: Any, handle: Any, token: str) -> None:
        self.ray, self.handle, self.token = ray, handle, token
        self.spec = ""

    def wait_ready(self, timeout: float = START_TIMEOUT) -> None:
        errors = self.ray.exceptions
        try:
            address = self.ray.get(self.handle.address.remote(), timeout=timeout)
        except errors.GetTimeoutError:
            raise EvalHarnessError(
                f"the policy service was not scheduled in {timeout:.0f} s (are --policy-gpus"
                " GPUs and a CPU free in the cluster?)"
            ) from None
        except errors.RayError as exc:
            raise EvalHarnessError(
                f"the policy service did not start: {ray_error_cause(exc)}"
            ) from None
        self.spec = f"remote:{address}"

    def stop(self) -> None:
        try:
            self.ray.kill(self.handle, no_restart=True)
        except Exception:
            pass


def start_ray_service(
    executor: RayExecutor,
    policy: str,
    checkpoint: str | None,
    args: dict[str, Any],
    max_batch: int,
    max_wait_ms: float,
    gpus: float,
) -> RayService:
    """Start the policy service actor on the executor's cluster and wait until it listens."""
    import secrets

    ray = executor.connect()
    token = secrets.token_urlsafe(32)
    executor.reserved_cpus += 1  # the service's CPU: not one for a simulator worker
    remote = ray.remote(num_cpus=1, num_gpus=gpus, max_restarts=0)(PolicyServiceActor)
    service = RayService(
        ray, remote.remote(policy, checkpoint, dict(args), token, max_batch, max_wait_ms), token
    )
    service.wait_ready()
    return service
