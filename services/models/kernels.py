"""Imported for its effect: the models' numba kernels (the one-hot convolution's and the ReLU
max pooling's) compiled into numba's cache where it lacks them, and loaded into this process.
`make kernels` imports it once, so that no command stops to compile them; a worker server
imports it before it forks any worker (its preload), so that every worker starts with the
kernels in memory, and with the numba modules their first call imports. Each kernel runs once
on a few values, on the calling thread: no torch thread, pool or session starts (numba's first
call loads scipy's BLAS, whose threads, like numpy's, end at a fork and start anew after it)."""

from services.models.one_hot_conv import compile_kernels as _compile_one_hot_conv
from services.models.relu_max_pool import compile_kernels as _compile_relu_max_pool

_compile_one_hot_conv()
_compile_relu_max_pool()
