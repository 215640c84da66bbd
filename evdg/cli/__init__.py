"""Command lines: flags and wiring only, one module per command.

Each command also runs by its short name, `python -m evdg.<command>`
(evdg/__init__.py maps it here); training is `python -m evdg.main`.
"""
