"""The documentation against the code: the reference pages name every parameter, topic and argument that exists,
the README stays short, its links lead somewhere, and no text in the repository tells the project's history."""
from __future__ import annotations

import difflib
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NODE_SOURCES = ("occmae_ros/occupancy_node.py", "occmae_ros/local_map_node.py")
# history words (this file, whose examples hold them, is left out of the search)
HISTORY = re.compile("|".join([r"\bsessions? \d", r"\bsession-\d", "this " + "round", "until " + "now",
                               "previous " + "rounds?", "this " + "session"]), re.IGNORECASE)


def page_drift(page: str) -> list[str]:
    """The lines in which ``page`` and the parser's reference (what docs/cli.md must be) differ."""
    from occmae_core.cli_reference import reference

    diff = difflib.unified_diff(page.splitlines(), reference().splitlines(), lineterm="", n=0)
    return [line for line in diff if line[:1] in "+-" and not line.startswith(("+++", "---"))]


def test_the_cli_page_is_the_parser_itself():
    page = (ROOT / "docs" / "cli.md").read_text()
    assert page_drift(page) == [], "docs/cli.md differs from the parser: python -m occmae_core.cli_reference > docs/cli.md"
    assert page_drift(page.replace("`--no-octomap`", "`--no-octo`"))  # a renamed argument is drift


def test_the_history_pattern_knows_the_words():
    for text in ("measured in session 9", "Sessions 5-11", "the session-8 checkpoint", "as this round showed",
                 "until now the node", "the previous rounds' pair", "this session's run"):
        assert HISTORY.search(text), text
    for text in ("a ROS session", "the sessions of pretraining", "around the sensor"):
        assert not HISTORY.search(text), text


def test_every_argument_of_every_command_is_on_the_cli_page():
    import argparse

    from occmae_core.cli import build_parser

    page = (ROOT / "docs" / "cli.md").read_text()

    def walk(parser):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for sub in a.choices.values():
                    yield from walk(sub)
            elif not isinstance(a, argparse._HelpAction):
                yield from (a.option_strings or [a.dest])

    missing = [arg for arg in walk(build_parser()) if f"`{arg}`" not in page]
    assert not missing, f"arguments missing from docs/cli.md: {missing}"


def test_every_parameter_and_topic_of_the_nodes_is_on_the_node_page():
    pytest.importorskip("rclpy")
    from occmae_ros import local_map_node, occupancy_node

    page = (ROOT / "docs" / "node.md").read_text()
    names = list(occupancy_node.PARAMETER_NAMES) + list(local_map_node.PARAMETER_NAMES)
    missing = [n for n in names if f"`{n}`" not in page]
    assert not missing, f"parameters missing from docs/node.md: {missing}"
    for source in NODE_SOURCES:
        text = (ROOT / source).read_text()
        declared = re.findall(r'\bp\("(\w+)"', text)
        module = occupancy_node if "occupancy_node" in source else local_map_node
        assert sorted(declared) == sorted(module.PARAMETER_NAMES), f"{source}: PARAMETER_NAMES is not what it declares"
        topics = re.findall(r'create_publisher\(\w+, "([^"]+)"', text)
        assert topics, source
        missing = [t for t in topics if f"`{t}`" not in page and t not in page]
        assert not missing, f"{source}: topics missing from docs/node.md: {missing}"


def test_the_readme_is_short_and_its_links_lead_somewhere():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    commands = readme.split("```bash\n", 1)[1].split("```", 1)[0].splitlines()
    assert [c.split()[0] for c in commands] == ["scripts/run_sample.sh", "scripts/test.sh"]  # the two set-up commands
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name} links to {target}, which does not exist"


def test_no_text_in_the_repository_tells_its_history():
    if (ROOT / ".git").exists():
        files = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                               capture_output=True, text=True, check=True).stdout.split()
    else:  # a copy without git (the mutation check's scratch copy): every file outside the build folders
        skip = {".venv", "out", "build", "install", "log", ".pytest_cache", ".hypothesis", "__pycache__"}
        files = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*")
                 if p.is_file() and not skip & set(p.relative_to(ROOT).parts) and ".egg-info" not in str(p)]
    hits = []
    for name in files:
        if not name.endswith((".py", ".md", ".sh", ".yaml", ".xml", ".txt", ".cfg", ".cpp")) or name in ("CHANGELOG.md", "tests/test_docs.py"):
            continue
        path = ROOT / name
        if not path.is_file():
            continue
        for k, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if HISTORY.search(line):
                hits.append(f"{name}:{k}: {line.strip()[:100]}")
    assert not hits, "history in the repository's text (it belongs in the git log and CHANGELOG.md):\n" + "\n".join(hits)


def _commands() -> list[tuple[str, str]]:
    """(page, command line) of every line of a ```bash block in the README and docs/, comments stripped."""
    out = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for block in re.findall(r"```bash\n(.*?)```", page.read_text(), re.S):
            for line in block.splitlines():
                line = re.sub(r"\s+#.*$", "", line).strip().rstrip("&").strip()
                if line and not line.startswith("#"):
                    out.append((page.name, line))
    return out


def test_every_command_in_the_docs_is_one_the_code_takes():
    """occmae commands parse with the real parser; node commands name an installed executable, a launch file that
    exists and parameters the node declares; scripts and examples exist. The README's evaluation and export quick
    starts run as written in tests/test_quick_starts.py; the long jobs by the tests of each command on small data,
    and the main job by scripts/run_sample.sh."""
    import shlex

    pytest.importorskip("rclpy")
    from occmae_core.cli import build_parser
    from occmae_ros import local_map_node, occupancy_node

    declared = {"occupancy_node": set(occupancy_node.PARAMETER_NAMES), "local_map_node": set(local_map_node.PARAMETER_NAMES),
                "bag_player": set(re.findall(r'declare_parameter\("(\w+)"', (ROOT / "occmae_ros/bag_player.py").read_text()))}
    scripts = set(re.findall(r'"(\w+) = occmae', (ROOT / "setup.py").read_text()))
    checked = 0
    for page, line in _commands():
        argv = shlex.split(line.split("&&")[-1].strip())
        exe = argv[0].removeprefix(".venv/bin/")
        if exe == "ros2" and argv[1] == "run":
            assert argv[2] == "occmae_ros" and argv[3] in scripts, (page, line)
            exe, argv = argv[3], argv[3:]
        elif exe == "ros2" and argv[1] == "launch":
            assert (ROOT / "launch" / argv[3]).is_file(), (page, line)
            checked += 1
            continue
        if exe == "occmae":
            try:
                build_parser().parse_args(argv[1:])
            except SystemExit:
                pytest.fail(f"{page}: `{line}` does not parse")
        elif exe in declared:
            assert exe in scripts, (page, line)
            params = [argv[i + 1].split(":=")[0] for i, a in enumerate(argv) if a == "-p"]
            assert set(params) <= declared[exe], (page, line, set(params) - declared[exe])
        elif exe == "python":
            assert (ROOT / argv[1]).is_file(), (page, line)
        elif exe.startswith(("scripts/", "benchmarks/")):
            assert (ROOT / exe).is_file(), (page, line)
        elif exe == "pip" and argv[1] == "install":
            # what a ROS workspace's pip adds: the packages and pins the bootstrap installs, nothing else
            wanted = dict(re.match(r"([\w.-]+)(?:==(\S+))?", a).groups() for a in argv[2:] if not a.startswith("-")
                          and "://" not in a)
            pins = {"torch": "2.13.0"}  # scripts/bootstrap.sh installs it first and alone
            for row in (ROOT / "requirements.txt").read_text().splitlines():
                m = re.match(r"([\w.-]+)\s*(?:==\s*(\S+)|[<>=!~].*)?$", row.strip())
                if m and not row.startswith("#"):
                    pins[m.group(1)] = m.group(2)
            assert "torch==2.13.0" in (ROOT / "scripts/bootstrap.sh").read_text()
            for name, version in wanted.items():
                assert name in pins, (page, line, name)
                assert version is None or version == pins[name], (page, line, name, version, pins[name])
        else:
            continue
        checked += 1
    assert checked >= 15


def test_every_command_named_in_the_text_takes_the_options_it_shows():
    """Commands quoted inline (`occmae eval --online --max-range`, `benchmarks/bench_node.py --row ...`), outside
    the bash blocks: an occmae option must be one its subcommand takes, a benchmark's one its script declares."""
    import argparse

    from occmae_core.cli import build_parser

    def options(words: list[str]) -> set[str]:
        parser = build_parser()
        for word in words:
            subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
            if not subs or word not in subs[0].choices:
                break
            parser = subs[0].choices[word]
        return {s for a in parser._actions for s in a.option_strings}

    bad, checked = [], 0
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
        for span in re.findall(r"`([^`]+)`", text):
            words = " ".join(span.split()).removeprefix(".venv/bin/python ").removeprefix(".venv/bin/").split()
            flags = [w.split("=")[0] for w in words[1:] if w.startswith("--")]
            if words[0].startswith("benchmarks/") and words[0].endswith(".py"):
                script = ROOT / words[0]
                source = script.read_text() if script.is_file() else ""
                bad += [(page.name, span, "no such script")] if not source else []
                bad += [(page.name, span, f) for f in flags if f'"{f}"' not in source]
            elif words[0] == "occmae":
                known = options([w for w in words[1:] if not w.startswith("-")][:2])
                bad += [(page.name, span, f) for f in flags if f not in known]
            else:
                continue
            checked += 1
    assert not bad, bad
    assert checked >= 30
