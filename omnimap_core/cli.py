"""The ``omnimap`` command: ``omnimap <command> [key=value ...]``.

Commands:
    run       map a dataset (Hydra app: overrides, ``-m`` multirun, ``--cfg job``, ``--help``)
    plugins   list every stage's implementations and the distribution each comes from; with
              overrides, mark the ones the composed config selects
"""

from __future__ import annotations

import logging
import sys

import hydra
from hydra import compose, initialize_config_module
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from .config import register_configs
from .errors import ConfigError, OmniMapError
from .pipeline import MappingPipeline
from .registry import DISABLED, STAGES, PluginRegistry

log = logging.getLogger("omnimap")

CONFIG_MODULE = "omnimap_configs"
USAGE = __doc__.split("\n", 2)[2]


@hydra.main(config_path=f"pkg://{CONFIG_MODULE}", config_name="config", version_base="1.3")
def run_app(cfg: DictConfig) -> None:
    output_dir = cfg.output_dir or HydraConfig.get().runtime.output_dir
    try:
        MappingPipeline(cfg).run(output_dir)
    except OmniMapError as exc:
        log.error("%s", exc)
        raise SystemExit(1) from None


def route_output_dir(overrides: list[str]) -> list[str]:
    """Send Hydra's own files (log, .hydra/) to ``output_dir`` too when the user names one."""
    given = [o.split("=", 1)[1] for o in overrides if o.startswith("output_dir=")]
    if not given or given[-1] in ("null", ""):
        return overrides
    if "-m" in overrides or "--multirun" in overrides:
        raise ConfigError("output_dir: every job of a multirun needs its own directory; set hydra.sweep.dir instead")
    if any(o.startswith("hydra.run.dir=") for o in overrides):
        return overrides
    return [*overrides, f"hydra.run.dir={given[-1]}"]


def plugins_command(overrides: list[str]) -> int:
    registry = PluginRegistry()
    register_configs(registry)
    selected = {}
    if overrides:
        with initialize_config_module(config_module=CONFIG_MODULE, version_base="1.3"):
            cfg = compose(config_name="config", overrides=overrides)
        selected = {stage: (cfg.get(stage) or {}).get("name") for stage in STAGES}
    for stage, info in STAGES.items():
        print(f"{stage} ({info.interface.__name__}{', optional' if info.optional else ''}):")
        rows = sorted(registry.available(stage).items())
        if info.optional:
            print(f"  {'*' if selected.get(stage) == DISABLED else ' '} {DISABLED:<14} stage switched off")
        for name, plugin in rows:
            mark = "*" if selected.get(stage) == name else " "
            print(f"  {mark} {name:<14} {plugin.spec.description}  [{plugin.distribution}]")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(f"usage: omnimap <command> [key=value ...]\n\n{USAGE}")
        return 0
    command, rest = argv[0], argv[1:]
    try:
        if command == "plugins":
            return plugins_command(rest)
        if command == "run":
            register_configs(PluginRegistry())
            sys.argv = ["omnimap run", *route_output_dir(rest)]
            run_app()
            return 0
    except OmniMapError as exc:
        print(f"omnimap {command}: {exc}", file=sys.stderr)
        return 1
    print(f"omnimap: unknown command '{command}'. Commands: run, plugins", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
