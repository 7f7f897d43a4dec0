"""The coordinator: `coordinator serve`, the job database, the scheduler, the checkpoint store,
the wire protocol, and the `pbrl` command-line client.

The coordinator never imports torch or `envs`: it schedules by ids and specs. The `pbrl train`
subcommand imports the worker's training code lazily, only when it runs.
"""
