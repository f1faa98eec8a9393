"""Workflows: the bodies of the commands that combine the layers below (load data, fit a model,
run the harness, write reports): ``evaluate`` (:mod:`.evaluate`) and ``demo`` (:mod:`.demo`).

Everything here is callable from Python; :mod:`navintent_torch.cli` only parses arguments.
"""
