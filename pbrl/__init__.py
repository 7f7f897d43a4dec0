"""The user's tools: the `pbrl` command (`pbrl.cli`), its reports (`pbrl.report`), the web
dashboard (`pbrl.dashboard`), progress displays (`pbrl.progress`) and `pbrl quickstart`.

The top layer: it may use the server and the worker (`pbrl train` runs the worker's procedures in
this process, importing them lazily, so every other command runs where torch is not installed).
"""
