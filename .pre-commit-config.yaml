# The same checks as `make lint` (and CI), run on the files of each commit.
# Install once with `pre-commit install`; the ruff version comes from the dev extra's environment.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
