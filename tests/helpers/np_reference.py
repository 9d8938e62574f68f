"""NumPy references that tests check the JAX code against."""

import numpy as np


def np_mlp(variables, x):
    """Independent forward pass: Dense, LeakyReLU(0.01) after every hidden layer, linear output."""
    layers = variables["params"]["MLP_0"]
    x = np.asarray(x, np.float64)
    for i in range(len(layers)):
        x = x @ np.asarray(layers[f"Dense_{i}"]["kernel"], np.float64) + np.asarray(
            layers[f"Dense_{i}"]["bias"], np.float64)
        if i < len(layers) - 1:
            x = np.where(x > 0, x, 0.01 * x)
    return x
