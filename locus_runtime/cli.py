"""The `locus` command line: one typer app, command groups in `locus_runtime.commands`.

Heavy imports (torch, zenoh, cvxpy) happen inside commands so `locus --help` stays fast.
"""
import typer

from locus_runtime.commands import core

app = typer.Typer(
    help="LOCUS: certified-safe learned lidar navigation — train, verify, evaluate, run.",
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
)
app.add_typer(core.app)


def main() -> None:
    app()
