"""The test session's runtime shape and dtype checks (jaxtyping + beartype, installed by
``conftest.py``) are active for jaxcal's functions and result classes."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxtyping import TypeCheckError

pytestmark = pytest.mark.skipif(
    os.environ.get("JAXCAL_TEST_TYPECHECK") == "0", reason="JAXCAL_TEST_TYPECHECK=0: checks off"
)


def test_kernel_shapes_are_checked_plain_and_under_jit():
    from jaxcal.geometry._linalg import matmul

    with pytest.raises(TypeCheckError, match="matmul"):
        matmul(jnp.zeros((2, 3)), jnp.zeros((4, 5)))
    with pytest.raises(TypeCheckError, match="matmul"):
        jax.jit(matmul)(jnp.zeros((2, 3)), jnp.zeros((4, 5)))
    # Broadcast batch axes are part of the annotation.
    assert matmul(jnp.zeros((7, 2, 3)), jnp.zeros((3, 4))).shape == (7, 2, 4)


def test_result_fields_are_checked():
    from jaxcal import LinearSolution

    with pytest.raises(TypeCheckError, match="LinearSolution"):
        LinearSolution(X=jnp.zeros((4, 3)), Z=jnp.eye(4))


def test_public_inputs_accept_numpy_and_keep_the_library_message():
    import jaxcal

    R = jaxcal.so3_exp(np.array([0.1, 0.2, 0.3]))
    assert R.shape == (3, 3)
    with pytest.raises(ValueError, match=r"so3_exp: omega must have shape \(\.\.\., 3\)"):
        jaxcal.so3_exp(np.zeros(2))
