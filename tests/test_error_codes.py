"""Every error code is declared once (``ErrorCode``, ``FailureCode``, ``ApiCode``), every code
used in the source is one of them, and every code has its HTTP status (``service.errors.STATUS``).

The source walk reads the code argument of each call that carries one (``InputError``,
``ApiError``, ``JobError``, ``problem``, ...): a string there that is not in the registry, or a
code built at run time (an f-string), fails.
"""

import ast
from pathlib import Path

import pytest

from mslcore.errors import ErrorCode, InputError
from service.errors import CODES, STATUS, ApiCode, code_table, failed_job_error, from_input_error
from worker.jobs import FailureCode

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mslcore", "worker", "service", "bench")
#: callables whose error code is the positional argument at this index (else ``code=``)
CODE_AT = {"ApiError": 0, "failed_job_error": 0, "InputError": 1, "problem": 1, "answer": 2}


def _code_arguments(tree: ast.AST):
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
        keywords = {k.arg: k.value for k in node.keywords}
        if name in CODE_AT and len(node.args) > CODE_AT[name]:
            yield node.args[CODE_AT[name]]
        elif "code" in keywords:
            yield keywords["code"]


def _sites():
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), filename=str(path))
            for argument in _code_arguments(tree):
                yield path.relative_to(ROOT).as_posix(), argument


def test_every_code_in_the_source_is_registered():
    unknown, built, literal = [], [], set()
    for where, argument in _sites():
        for node in ast.walk(argument):
            if isinstance(node, ast.JoinedStr):
                built.append(f"{where}:{node.lineno}")
            elif isinstance(node, ast.Constant) and isinstance(node.value, str):
                literal.add(where)
                if node.value not in CODES:
                    unknown.append(f"{where}:{node.lineno}: {node.value!r}")
    assert not unknown, f"codes not in the registry: {unknown}"
    assert not built, f"codes built at run time: {built}"
    assert not literal, f"pass a Code member, not a string: {literal}"


def test_the_walk_sees_the_raise_sites():
    # guards the test above against a walk that finds nothing
    places = {where for where, _ in _sites()}
    assert {"mslcore/errors.py", "mslcore/io/headers.py", "service/jobs.py"} <= places
    assert {
        "worker/runner.py",
        "service/uploads.py",
        "service/routes.py",
        "service/errors.py",
    } <= places
    codes = {ast.unparse(a) for where, a in _sites() if where == "service/errors.py"}
    assert {
        "ApiCode.INVALID_PARAMETER",
        "FailureCode.INTERNAL",
    } <= codes  # answer(request, s, code)


def test_each_code_is_declared_once_with_a_meaning():
    values = [str(code) for registry in (ErrorCode, FailureCode, ApiCode) for code in registry]
    assert len(values) == len(set(values)), sorted(v for v in values if values.count(v) > 1)
    assert all(code.meaning and "\n" not in code.meaning for code in CODES)


def test_every_code_has_its_status():
    assert set(STATUS) == set(CODES)
    assert [code for code, status in STATUS.items() if status is None] == [ApiCode.HTTP_ERROR]
    assert all(400 <= status < 600 for status in STATUS.values() if status is not None)


def test_codes_serialise_as_their_strings():
    error = InputError("3 points", ErrorCode.TOO_FEW_POINTS)
    assert error.code == "too_few_points" and f"{error.code}" == "too_few_points"
    assert InputError("x", "truncated").code is ErrorCode.TRUNCATED
    with pytest.raises(ValueError):
        InputError("x", "no_such_code")


@pytest.mark.parametrize(
    ("code", "status"),
    [("unknown_format", 415), ("unreadable", 400), ("too_few_points", 422), ("too_large", 413)],
)
def test_an_input_error_answers_its_codes_status(code, status):
    answer = from_input_error(InputError("why", code))
    assert (answer.status, answer.code, answer.message) == (status, code, "why")


def test_a_failed_jobs_reason_answers_422_or_500():
    assert failed_job_error(ErrorCode.UNREADABLE, "x").status == 422
    assert failed_job_error(FailureCode.WORKER_LOST, "x").status == 500


def test_readme_lists_every_code():
    assert code_table() in (ROOT / "README.md").read_text()
