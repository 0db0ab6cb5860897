"""The policy service: one policy instance answers every simulator worker.

`protocol` is the versioned wire format (msgpack over a websocket), `server` the batching server
behind `evalharness serve` and `run --policy-service`, `client` the `RemotePolicy` a worker
builds for `--policy remote:HOST:PORT`, `local` the policy process `run --policy-service`
starts. Transport and batching decide only *where* a policy runs: every trial carries its key and
noise seed, so its outcome is the same in-process, batched in the service, or served remotely.
Nothing here is imported by `evalharness --help`.
"""
