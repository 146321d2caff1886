"""`larpose` lists the commands of the installed packages (entry-point group larpose.commands)."""

import subprocess
import sys


def _commands(blocked: tuple[str, ...]) -> set[str]:
    """The subcommand names `larpose` registers with the packages `blocked` made unimportable."""
    code = ("import sys\n"
            f"for name in {blocked!r}: sys.modules[name] = None\n"
            "from larpose.cli import build_parser\n"
            "action = next(a for a in build_parser()._actions if a.dest == 'command')\n"
            "print(' '.join(sorted(action.choices)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return set(done.stdout.split())


def test_every_step_registers_its_command():
    assert _commands(()) == {"data", "train", "eval", "reproduce", "export", "serve", "bench"}


def test_a_missing_package_leaves_out_only_its_commands():
    assert _commands(("training", "export", "bench", "models")) == {"data", "serve"}
