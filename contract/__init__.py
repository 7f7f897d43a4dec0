"""The contract: what the coordinator, the worker and the `pbrl` commands all speak.

- `contract.protocol`: every message on the wire, its encoding and its limits;
  `contract.transport` and `contract.client`: the client end of a connection.
- `contract.jobs`: the job-spec model, its one validation, and what a job expands into.
- `contract.crossings`: when an adversary has exploited its victim (timesteps-to-exploit).
- `contract.store`: content-addressed blobs (the coordinator's store, a worker's cache).

It sits above the games (`envs`) and the PPO settings (`policies.settings`) and below both the
server and the worker; it never imports torch or a database.
"""
