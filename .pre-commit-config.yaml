# `pre-commit install` once; then each commit runs the same linters as .ci/run (LINT_CMD), with the
# versions of the venv (constraints.txt), not pre-commit's own copies.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check .
        entry: ruff check .
        language: system
        pass_filenames: false
        types: [python]
      - id: mypy
        name: mypy dcpi/geometry.py dcpi/_kernels.py dcpi/losses dcpi/eval
        entry: mypy dcpi/geometry.py dcpi/_kernels.py dcpi/losses dcpi/eval
        language: system
        pass_filenames: false
        types: [python]
