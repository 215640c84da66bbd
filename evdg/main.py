"""Training: `python -m evdg.main --config=configs/joint.py [flags]`.

The command itself is `evdg.cli.train` (its docstring lists the flags);
this name stays because configs, scripts and the docs run it.
"""

from evdg.cli import train

if __name__ == "__main__":
  train.run()
