"""The training pipeline: a graph of stages (`stages.py`), each in its own module, walked by
the driver (`run.py`); `trained.load_run` turns a finished run folder back into an agent.

Modules: `budget` (what each stage may spend), `graph` (how a stage is declared, known
finished, and run), `batches` / `setup` / `starts` (what the stages share), one module per
stage, `cem_loop` (the two CEM stages' loop), `metrics` (their figures), `run`, `trained`.
"""
