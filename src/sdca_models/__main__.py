"""``python -m sdca_models`` (and ``torchrun -m sdca_models``) is the ``sdca`` command."""

from sdca_models.app.cli import entry

if __name__ == "__main__":
    entry()
