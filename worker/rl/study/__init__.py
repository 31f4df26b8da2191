"""Studies (issue 14): methods x seeds x envs trained under one budget, evaluated under one
protocol, cross-validated against each other's herds, and reported as Table 1.

- `spec`: the study spec (JSON) and its validation, errors naming the dotted field;
- `steps`: its expansion into train, evaluate and cross steps with dependencies, stable
  ids and digests, and a topological order (data, shared by the local runner and the
  service);
- `local`: the local runner (`rolah study run`), a directory as the store of finished
  steps, and the report regenerated from it.

`spec` and `steps` need no torch or MuJoCo (the API process may load them).
docs/studies.md describes the format and the commands.
"""
