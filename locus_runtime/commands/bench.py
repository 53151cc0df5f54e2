"""`locus bench …`: one group for every benchmark; each area registers its command on `bench_app`.

(`locus bench record` lives in commands/record.py, the runtime's latency benchmark in
commands/runtime.py; they import `bench_app` from here.)
"""
import typer

bench_app = typer.Typer(help="Benchmarks: print measured numbers, optionally save them as JSON.",
                        no_args_is_help=True)
app = typer.Typer()
app.add_typer(bench_app, name="bench")
