"""`larpose export` on the command line: torch-free until it runs, clear errors, the extra named."""

import subprocess
import sys
from pathlib import Path

import pytest

from larpose.cli import build_parser
from larpose.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_parser_knows_the_export_options(tmp_path):
    args = build_parser().parse_args(["export", str(tmp_path / "run"), "--out", str(tmp_path / "b"),
                                      "--quantize", "int8", "--iterations", "2"])
    assert (args.run_dir, args.out, args.quantize, args.iterations) == (tmp_path / "run", tmp_path / "b", "int8", 2)
    assert (args.max_iterations, args.samples_per_scene, args.overwrite) == (10, 1, False)
    with pytest.raises(SystemExit):
        build_parser().parse_args(["export", "run", "--out", "b", "--quantize", "int4"])


def test_registering_the_command_imports_no_torch():
    done = _python("import sys; from larpose.cli import build_parser; build_parser(); "
                   "print(sorted(m for m in ('torch', 'onnx', 'export.export_bundle') if m in sys.modules))")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_without_torch_it_names_the_extra(tmp_path):
    done = _python("import sys; sys.modules['torch'] = None; from larpose.cli import main; "
                   f"sys.exit(main(['export', {str(tmp_path)!r}, '--out', {str(tmp_path / 'b')!r}]))")
    assert done.returncode == 1
    assert "pip install 'larpose[train]'" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_missing_run_is_one_clear_error(tmp_path, capsys):
    pytest.importorskip("torch")
    assert cli_main(["export", str(tmp_path / "no-run"), "--out", str(tmp_path / "b")]) == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "no-run" / "apr.pt") in err
    assert not (tmp_path / "b").exists()


def test_rejects_more_default_iterations_than_allowed(tmp_path, capsys):
    argv = ["export", str(tmp_path / "run"), "--out", str(tmp_path / "b"), "--iterations", "4", "--max-iterations", "3"]
    assert cli_main(argv) == 2
    assert "--iterations 4 exceeds --max-iterations 3" in capsys.readouterr().err
