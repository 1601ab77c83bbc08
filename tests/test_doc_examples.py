"""scripts/check_doc_examples.py: a marked example is re-run and compared, written in with
--write, an expected failing status shows its error line, and run-to-run values compare as
placeholders."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "check_doc_examples.py"


def _page(tmp_path: Path, text: str) -> Path:
    page = tmp_path / "examples.txt"  # the script reads any text file it is given
    page.write_text(text)
    return page


def _check(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_changed_output_is_a_diff_and_write_puts_the_new_one_in(tmp_path: Path) -> None:
    page = _page(tmp_path, "<!-- check_doc_examples: echo now -->\n```\n$ echo now\nthen\n```\n")
    p = _check(page)
    assert p.returncode == 1
    assert "-then" in p.stdout and "+now" in p.stdout
    assert _check("--write", page).returncode == 0
    assert page.read_text() == "<!-- check_doc_examples: echo now -->\n```\n$ echo now\nnow\n```\n"
    assert _check(page).returncode == 0


def test_an_expected_error_shows_its_line_and_a_wrong_status_fails(tmp_path: Path) -> None:
    cmd = "echo bad >&2; exit 2"
    ok = f"<!-- check_doc_examples: exit=2 {cmd} -->\n```\n$ {cmd}\nbad\n```\n"
    assert _check(_page(tmp_path, ok)).returncode == 0
    assert _check(_page(tmp_path, ok.replace("\nbad\n", "\ngood\n"))).returncode == 1
    unexpected = "<!-- check_doc_examples: exit 3 -->\n```\n$ exit 3\n```\n"
    p = _check(_page(tmp_path, unexpected))
    assert p.returncode == 1 and "exited 3, expected 0" in p.stderr


def test_run_directories_compare_as_placeholders(tmp_path: Path) -> None:
    cmd = "echo run: runs/20991231-235959-sim"
    page = _page(
        tmp_path,
        f"<!-- check_doc_examples: {cmd} -->\n```\n$ {cmd}\nrun: runs/20261225-042021-sim\n```\n",
    )
    assert _check(page).returncode == 0
    other_kind = page.read_text().replace("042021-sim", "042021-eval")
    assert _check(_page(tmp_path, other_kind)).returncode == 1


def test_a_malformed_marker_is_exit_2(tmp_path: Path) -> None:
    page = _page(tmp_path, "<!-- check_doc_examples: echo a -->\n```\n$ echo b\nb\n```\n")
    p = _check(page)
    assert p.returncode == 2 and "expected '$ echo a'" in p.stderr
    assert _check(_page(tmp_path, "no examples\n")).returncode == 2


def test_where_the_checkout_lies_compares_as_a_placeholder(tmp_path: Path) -> None:
    """A page written in one checkout still matches in a clone elsewhere."""
    cmd = "echo policy /tmp/clone-7/robots/widowx/policies/pick_cube"
    shown = "policy /work/main/robots/widowx/policies/pick_cube"
    page = _page(tmp_path, f"<!-- check_doc_examples: {cmd} -->\n```\n$ {cmd}\n{shown}\n```\n")
    assert _check(page).returncode == 0
    other = page.read_text().replace("main/robots/widowx", "main/robots/piper")
    assert _check(_page(tmp_path, other)).returncode == 1
