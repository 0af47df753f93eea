"""The ``modest-bench`` command. One module per verb; each imported only when run,
so ``modest-bench --help`` stays fast and torch/ray load only for the verbs that use them."""

from __future__ import annotations

import importlib
import importlib.util
import sys

import click

from ..errors import ModestBenchError

#: verb -> "module:function" under modest_bench.cli
VERBS = {
    "synth": "synth:synth",
    "convert": "convert:convert",
    "pp-score": "pp_score:pp_score",
    "seeds": "seeds:seeds",
    "pseudo-labels": "pseudo_labels:pseudo_labels",
    "train": "train:train",
    "predict": "predict:predict",
    "selftrain": "selftrain:selftrain",
    "eval": "eval:eval_cmd",
    "validate": "validate:validate",
    "plot": "plot:plot",
    "demo": "demo:demo",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return [v for v in VERBS if importlib.util.find_spec(f"{__name__}.{VERBS[v].split(':')[0]}")]

    def get_command(self, ctx, name):
        if name not in VERBS:
            return None
        module, attr = VERBS[name].split(":")
        return getattr(importlib.import_module(f"{__name__}.{module}"), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="modest-bench")
def cli():
    """MODEST without labels: convert repeated-traversal logs, compute PP scores and
    seeds, self-train a detector, and benchmark any detector's outputs."""


#: the exit codes README's "Reliability" promises
EXIT_OK, EXIT_WORK, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def os_error_line(e: OSError) -> str:
    """``[Errno 28] No space left on device: 'x'`` as ``x: no space left on device``."""
    what = (e.strerror or type(e).__name__).lower() if e.strerror else str(e)
    names = [n for n in (e.filename, getattr(e, "filename2", None)) if n]
    return ": ".join([*map(str, names), what])


def main(argv=None):
    """Console entry point, the one place where failures become exit codes: every expected
    failure prints one line. 2 bad usage or input (ModestBenchError, click usage errors);
    1 failed work (WorkError, and any OSError: disk full, read-only folder, permission);
    130 interrupted (Ctrl-C). Anything else is a bug and keeps its traceback."""
    try:
        cli.main(args=argv, prog_name="modest-bench", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("Aborted.", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except click.ClickException as e:
        e.show()
        sys.exit(e.exit_code)
    except ModestBenchError as e:
        click.echo(f"Error: {e}", err=True)
        sys.exit(getattr(e, "exit_code", EXIT_INPUT))
    except click.exceptions.Exit as e:
        sys.exit(e.exit_code)
    except KeyboardInterrupt:  # raised outside a command's body (while importing it)
        click.echo("Aborted.", err=True)
        sys.exit(EXIT_INTERRUPTED)
    except OSError as e:
        click.echo(f"Error: {os_error_line(e)}", err=True)
        sys.exit(EXIT_WORK)
    except MemoryError:
        click.echo("Error: out of memory", err=True)
        sys.exit(EXIT_WORK)
