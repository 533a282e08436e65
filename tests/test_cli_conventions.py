"""What a new user meets (issue 13): help for every command and option, `robofmu info` and
`robofmu models`, --signals that cannot swallow a CSV, a warning when an observer's own hold
does not fit the coupling, the README's shell lines safe in zsh, one figure style with progress,
and an interrupted build that says what it replaced and leaves nothing behind."""
import argparse
import importlib
import re
from pathlib import Path

import pytest

from robofmu import cli
from robofmu.cli import main, make_parser

REPO = Path(__file__).resolve().parent.parent


def subcommands():
    parser = make_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return parser, sub.choices


def test_every_command_and_option_is_described_with_its_default():
    parser, commands = subcommands()
    assert set(commands) == set(cli.COMMANDS)
    for name, sub in commands.items():
        assert sub.description and len(sub.description) > 40, name
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and len(action.help) > 10, (name, action.dest)
            optional_value = action.option_strings and action.nargs != 0 and not action.required
            if optional_value:
                assert "default" in action.help, (name, action.dest, action.help)
    compare = commands["compare"].format_help()
    assert "0 within tolerance, 1 not, 2 bad input" in " ".join(compare.split())
    top = " ".join(parser.format_help().split())
    assert "128 + N" in top and "130 Ctrl-C" in top


def test_help_names_only_what_exists():
    """Every robofmu.x.y a help text mentions can be imported, and every command it names exists."""
    parser, commands = subcommands()
    texts = [parser.format_help()] + [sub.format_help() for sub in commands.values()]
    for name in {m for text in texts for m in re.findall(r"\brobofmu(?:\.\w+)+", text)}:
        module, _, attribute = name.rpartition(".")
        try:
            importlib.import_module(name)
        except ImportError:
            assert hasattr(importlib.import_module(module), attribute), name
    for command in {m for text in texts for m in re.findall(r"`robofmu ([a-z][a-z-]*)", text)}:
        assert command in commands, command


def test_info_lists_parameters_with_unit_default_and_description(fmu_dir, capsys):
    assert main(["info", "ReducedOrderObserver", "--fmus", str(fmu_dir)]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ") and len(line.split()) > 2}
    assert rows["N[1..2]"].split()[1:4] == ["1/s", "-30,", "-30"] and "Observer pole" in rows["N[1..2]"]
    assert rows["h_int"].split()[1:3] == ["s", "0.001"]
    assert rows["integrator"].split()[1:3] == ["string", "'rk4'"]
    assert rows["tau[1..2]"].split()[1] == "N.m" and "inputs" in out
    assert "(q)" in rows["dq_hat[1..2]"]                              # its feedthrough
    assert main(["models", "--fmus", str(fmu_dir)]) == 0
    models = capsys.readouterr().out.split()
    assert {"BN2DoF", "ReducedOrderObserver", "PDGravity", "VDCObserver2"} <= set(models)
    assert main(["info", "ReducedOrderObsrever", "--fmus", str(fmu_dir)]) == 2
    assert "did you mean ReducedOrderObserver?" in capsys.readouterr().err


def test_signals_cannot_swallow_a_csv(tmp_path, capsys):
    reference = REPO / "scenarios" / "reference" / "khelfi_p2p_roo.csv"
    out = tmp_path / "p.png"
    assert main(["plot", "--signals", "plant.q[1]", str(reference), "--out", str(out)]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert main(["compare", "--signals", "plant.q[1],plant.q[2]", str(reference), str(reference)]) == 0


def test_interpolation_asked_for_under_jacobi_warns_once_naming_the_connections(fmu_dir, tmp_path, capsys):
    """The VDC scenarios interpolate q ([holds]); under jacobi no source has stepped when its
    target steps, so the master extrapolates it and says so in one warning (issue 11)."""
    args = ["run", "humaloja_vdc2", "--stop", "0.004", "--fmus", str(fmu_dir), "--out", str(tmp_path / "r.csv")]
    assert main(args) == 0
    assert "robofmu: warning" not in capsys.readouterr().err         # gauss-seidel, plant first: interpolated
    assert main(args + ["--ordering", "jacobi"]) == 0
    # (the other warning, of the models, is tests/test_start_warnings.py's)
    warning = [line for line in capsys.readouterr().err.splitlines() if line.startswith("robofmu: warning")]
    assert warning == ["robofmu: warning: hold interpolate under jacobi: no source has stepped when its target "
                       "steps, so plant.q -> observer.q is extrapolated instead"]


def test_readme_quotes_bracketed_names_in_shell_lines():
    """zsh globs an unquoted plant.q[1]."""
    for document in (REPO / "README.md", *sorted((REPO / "docs").glob("*.md")),
                     REPO / "scenarios" / "studies" / "README.md"):
        blocks = re.findall(r"```sh\n(.*?)```", document.read_text(), flags=re.S)
        for line in "\n".join(blocks).splitlines():
            code = "" if line.lstrip().startswith("#") else line.split(" #")[0]
            unquoted = re.sub(r"'[^']*'|\"[^\"]*\"", "", code)
            assert not re.search(r"\w\[\d+\]", unquoted), (document.name, line)


def test_figures_share_one_style_and_report_progress(fmu_dir, tmp_path, monkeypatch):
    """Short real runs of the shipped scenarios through the figure code: every time axis is
    't (s)', every other axis names its unit, and progress comes per figure."""
    from robofmu import api
    from robofmu.cosim import plotting
    from robofmu.study import figures, figures_vdc

    labels = []
    real_save = plotting.save_figure

    def save(fig, out, dpi=120, inputs=()):
        for ax in fig.axes:
            if ax.get_xlabel() or ax.get_ylabel():
                labels.append((Path(out).name, ax.get_xlabel(), ax.get_ylabel()))
        return real_save(fig, out, dpi, inputs)

    monkeypatch.setattr(plotting, "save_figure", save)
    khelfi = {name: api.run(f"khelfi_{name}", stop=0.05, fmu_dir=fmu_dir, build=False) for name in figures.RUNS}
    vdc = {key: api.run(name.removesuffix(".toml"), stop=0.05, every=1, fmu_dir=fmu_dir, build=False)
           for key, name in figures_vdc.SCENARIOS.items()}
    done = []
    paths = figures.khelfi_figures(tmp_path, fmu_dir, khelfi, progress=done.append)
    paths += figures_vdc.vdc_figures(tmp_path, fmu_dir, vdc, progress=done.append)
    assert [p.name for p in paths] == [f"khelfi_fig{k}.png" for k in range(1, 9)] + figures_vdc.FIGURES
    assert done == [f"drew {p.name}" for p in paths]
    for name, x, y in labels:
        assert x in ("t (s)", ""), (name, x)
        if x:
            assert re.search(r"\((rad|rad/s)\)$", y) or y == "v of (42)", (name, y)


def test_progress_is_a_line_per_item_off_a_terminal(capsys):
    import io

    from robofmu.progress import Progress

    stream = io.StringIO()
    with Progress("figures", 3, stream=stream) as progress:
        for label in ("ran a", "drew b", "drew c"):
            progress.advance(label)
    lines = stream.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == ["robofmu figures: 1/3 ran a", "robofmu figures: 2/3 drew b",
                                                       "robofmu figures: 3/3 drew c"]


def test_an_interrupted_build_says_what_it_replaced_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    import robofmu.build as build

    real, calls = build.build_fmu, []

    def interrupted_at_the_third(*args, **kwargs):
        calls.append(args[0].name)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(build, "build_fmu", interrupted_at_the_third)
    assert main(["build", "--fmus", str(tmp_path)]) == 130
    out, err = capsys.readouterr()
    assert err.strip() == "robofmu build: interrupted after building 2 FMUs (listed above); the others are as they were"
    assert out.split() == [str(tmp_path / f"{name}.fmu") for name in calls[:2]]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f"{name}.fmu" for name in calls[:2])


def test_a_build_leaves_no_lock_file(tmp_path, capsys):
    """The folder itself is locked; an empty .build.lock of an older robofmu is removed."""
    (tmp_path / ".build.lock").touch()
    assert main(["build", "--fmus", str(tmp_path), "--no-shim"]) == 0
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == sorted(line.split("/")[-1] for line in capsys.readouterr().out.split())
    assert all(name.endswith(".fmu") for name in names)
