"""The command lines the docs show use only flags their CLI defines (absl matches flag
names exactly: a documented ``--data-dir`` that only exists as ``--data_dir`` fails)."""

import json
import re

import pytest
from conftest import REPO_ROOT, run_python

DOCS = [REPO_ROOT / "README.md", REPO_ROOT / "train.py", REPO_ROOT / "evaluate.py",
        *sorted((REPO_ROOT / "configs").glob("*.py")),
        *sorted((REPO_ROOT / "pretrained").glob("*/MODEL.md"))]
# absl CLIs: the flag names they answer to, aliases included, from a fresh process (train.py
# and evaluate.py both define --config, so they cannot share one).
_ABSL_NAMES = "import json, {module}; from absl import flags; print(json.dumps(list(flags.FLAGS)))"


def _commands(cli: str) -> list[tuple[str, str]]:
    """(file, command line) for every ``python CLI ...`` in the docs, continuations joined."""
    found = []
    for path in DOCS:
        text = path.read_text().replace("\\\n", " ")
        for match in re.finditer(rf"python {re.escape(cli)}(?P<args>[^\n`]*)", text):
            found.append((path.relative_to(REPO_ROOT).as_posix(), match["args"]))
    return found


def _flag_names(args: str) -> list[str]:
    return [token[2:].split("=")[0] for token in args.split() if token.startswith("--")]


@pytest.mark.parametrize("cli, module", [("train.py", "train"), ("evaluate.py", "evaluate")])
def test_documented_absl_flags_exist(cli, module):
    defined = set(json.loads(run_python(_ABSL_NAMES.format(module=module)).stdout))
    commands = _commands(cli)
    assert len(commands) >= 5, commands  # the scan finds the docs' commands
    for where, args in commands:
        for name in _flag_names(args):
            if name.startswith("config."):  # an override of a config field
                continue
            known = name in defined or (name.startswith("no") and name[2:] in defined)
            assert known, f"{where}: `python {cli}{args}` uses --{name}, which {cli} lacks"


def test_documented_predict_flags_exist():
    from vtp_jax import predict

    parser = predict._parser()
    defined = {opt[2:] for action in parser._actions for opt in action.option_strings}
    commands = _commands("-m vtp_jax.predict")
    assert commands
    for where, args in commands:
        for name in _flag_names(args):
            assert name in defined, f"{where}: vtp_jax.predict has no --{name}"


def test_evaluate_answers_to_dashed_and_underscored_names():
    code = ("import evaluate; from absl import flags; "
            "flags.FLAGS(['evaluate.py', '--checkpoint', 'x', '--data-dir', 'd', "
            "'--pred_2d', 'p', '--use-gt-roots', '--cpn-refine', 'gaussian']); "
            "f = flags.FLAGS; print(f.data_dir, f.pred_2d, f.use_gt_roots, f.cpn_refine)")
    assert run_python(code).stdout.split() == ["d", "p", "True", "gaussian"]
