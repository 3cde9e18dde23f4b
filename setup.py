"""Builds the native Winograd convolution (hpe_jax/nn/native/winograd.cc, an XLA FFI handler) with the
package, where an x86-64 C++17 compiler is at hand. It is optional: without it (no compiler, another CPU)
the install goes on and hpe_jax runs every convolution on XLA's own kernels (hpe_jax.nn.winograd says why).
The XLA FFI headers it needs are jaxlib 0.10.2's, in hpe_jax/nn/native/include (pyproject pins jax 0.10)."""

import platform

from setuptools import Extension, setup

native = []
if platform.machine().lower() in ("x86_64", "amd64"):
    native.append(
        Extension(
            "hpe_jax.nn.native._winograd",
            sources=["hpe_jax/nn/native/winograd.cc"],
            include_dirs=["hpe_jax/nn/native/include"],
            # AVX2 + FMA: the kernel's vector code (hpe_jax.nn.winograd loads it only on CPUs that have both).
            extra_compile_args=["-std=c++17", "-O3", "-mavx2", "-mfma", "-Wno-attributes", "-Wno-return-type"],
            language="c++",
            optional=True,
        )
    )

setup(ext_modules=native)
