"""Evaluation: the online harness (:mod:`.harness`), metrics (:mod:`.metrics`) and reports
(:mod:`.report`): scoring predictions against what happened. The commands that load data, fit
models and run the harness are in :mod:`navintent_torch.workflows`.
"""
