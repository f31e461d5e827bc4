"""Experiments: closed-loop trials, the paper's study, logs, plots and videos.

:func:`~continuum_servo.experiments.trial.run_trial` composes the simulator, the vision
front end and the controller; the other modules turn its records into files and figures.
"""
