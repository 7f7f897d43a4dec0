"""The server: `coordinator serve`, its job database, scheduler, leases and results.

It answers the messages of `contract.protocol` from workers and from the `pbrl` commands, keeps
every job, lease and result in a SQL database (`coordinator.models` is the schema) and checkpoints
in `contract.store`'s content-addressed store. It schedules by ids and specs: it never imports
torch, nor the worker. See docs/architecture.md for the map of its modules.
"""
