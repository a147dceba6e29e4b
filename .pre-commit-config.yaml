# Local hooks only (`language: system`): they run the ruff and mypy of the environment
# that `python -m pip install -e ".[dev]"` made (the lint extra), so pre-commit needs no
# network to fetch hook repositories, and the versions are those pyproject.toml pins.
#   pre-commit install          # once, in a clone
#   pre-commit run --all-files  # by hand
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (pgjax/, configured in pyproject.toml)
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
