"""The `rolah` command: one entry point, one module per subcommand.

Subcommands import their modules lazily, so `rolah train` never loads the
web stack and `rolah serve` never loads MuJoCo in the API process (train specs
are validated against worker/rl/env_catalog.py; tests/unit/test_options.py
checks that no MuJoCo module is imported).
"""

from __future__ import annotations

import importlib
import sys

# name -> (module with `main(argv: list[str]) -> int`, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("worker.rl.cli_train", "train an agent against an adversarial herd"),
    "bench": ("worker.rl.bench", "measure the rollout engine and optimizer throughput"),
    "serve": ("server.serve", "run the API server and worker processes"),
    "worker": ("worker.runner", "run one worker process that claims and runs jobs"),
    "evaluate": ("worker.rl.cli_evaluate", "evaluate a checkpoint's robustness"),
    "report": ("worker.rl.cli_report", "put several runs' evaluations side by side"),
    "study": ("worker.rl.cli_study", "run a whole comparison (methods x seeds x envs) from a spec"),
}


def usage() -> str:
    lines = ["usage: rolah COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<10} {text}" for name, (_, text) in SUBCOMMANDS.items()]
    lines.append("")
    lines.append("Run `rolah COMMAND --help` for a command's options.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in SUBCOMMANDS:
        print(f"rolah: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    return int(module.main(rest) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
