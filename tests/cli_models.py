"""A user's own model module, for ``python -m pomdpjax eval --env tests.cli_models:...``.

Crying Baby (a two-state problem, written as a user would with ``tabular_pomdp``):
the baby is hungry (state 1) or not (state 0); feeding (action 1) makes it not
hungry; a hungry baby cries with probability 0.8, a sated one with 0.1.
"""
import numpy as np

import pomdpjax as pj


def make_model():
    """The Crying Baby model (ignore = 0, feed = 1; quiet = 0, crying = 1)."""
    T = np.array([[[0.9, 0.1], [0.0, 1.0]],          # ignore: hunger comes with p 0.1
                  [[1.0, 0.0], [1.0, 0.0]]])          # feed: sated
    O = np.array([[[0.9, 0.1], [0.2, 0.8]]] * 2)     # P(cry | sated) 0.1, P(cry | hungry) 0.8
    R = np.array([[0.0, -10.0], [-5.0, -15.0]])      # R[a, s]
    return pj.tabular_pomdp(T, O, R, b0=[1.0, 0.0], discount=0.9)


def make_model_and_belief():
    """The model and a belief of its own: 80% sure the baby is hungry."""
    model = make_model()
    return model, pj.Histogram.create([0.2, 0.8])


def not_a_model():
    return 42
