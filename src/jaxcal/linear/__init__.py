"""Closed-form solvers of ``A_i X = Z B_i``: dual quaternion, Kronecker, Zhuang, Shah, and a
consensus of them on random pose subsets."""

from ._consensus import Consensus as Consensus
from ._consensus import consensus as consensus
from ._dual_quaternion import dual_quaternion as dual_quaternion
from ._kronecker import kronecker as kronecker
from ._shah import shah as shah
from ._solution import LinearSolution as LinearSolution
from ._zhuang import zhuang as zhuang

#: The linear solvers by name.
LINEAR_METHODS = {
    "dual_quaternion": dual_quaternion,
    "kronecker": kronecker,
    "zhuang": zhuang,
    "shah": shah,
}
