"""The project's command lines, one thin ``main_*`` module each (evo's ``main_ape.py``
beside ``core/metrics.py``): every module parses its flags, configures logging and progress
bars, calls the library's functions and runs through the one error wrapper
(``datasets.cli.run_cli``: the project's errors are one ``error:`` line and exit code 1).

Console scripts (``pyproject.toml``) and the older forms that stay:

- ``trust3r-slam``: ``main_slam``, the main job (``python run_tum.py``);
- ``trust3r-sweep``: ``main_sweep``, sweeps on Ray (``python -m slam.sweep``);
- ``trust3r-compare``: ``main_compare``, the paired protocol
  (``python benchmarks/compare_schemes.py``);
- ``trust3r-train``: ``main_train``, training (``python -m uncertainty.training``);
- ``trust3r-uq``: ``main_uq``, the uncertainty evaluation (``python -m uncertainty.uq_eval``);
- ``trust3r-fetch``: ``main_fetch``, TUM / 7-Scenes downloads (``python -m datasets.fetch``);
- ``trust3r-synthetic``: ``main_synthetic``, the synthetic generator
  (``python -m datasets.synthetic``).

Each module's ``main(argv=None) -> int`` runs the command in-process and returns its exit
code. The console scripts enter through ``trust3r_cli.scripts`` (one light function per
command), which imports the command's module under early signal handlers, so that a Ctrl-C
while torch is still importing is one line and exit code 130, then runs its ``main`` and
exits with its code. This package is
the top layer (``tests/test_layers.py``): it may import every other package and none
imports it, except the ``if __name__ == "__main__":`` blocks that keep the ``python -m``
forms working.
"""
