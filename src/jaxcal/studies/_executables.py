"""A compiled single-device program loaded on another device without compiling it again.

:func:`jaxcal.run_study`'s ``"dispatch"`` mode runs one program per device, and a
``jax.stages.Compiled`` is bound to the device it was compiled for: each device paid a full
XLA compile (the refined Figure-1 study on 2 CPU devices, jax 0.10.2: 14.6 s of compile
for two copies of one program, compiled at once in threads). The machine code does not
depend on which device of a kind runs it; JAX's own persistent compilation cache relies
on that for GPUs (its key leaves the device assignment out there and a cached executable is
loaded with the new one). :func:`copy_to_device` does the same in memory: it serialises
the executable with ``jax.experimental.serialize_executable`` and deserialises it with its
device references and the XLA device assignment pointed at ``device``.

This uses JAX internals (``serialize_executable``'s unpickler, ``compiler``'s compile
options); :func:`copy_to_device` returns ``None`` whenever anything in it fails, and the
caller then compiles as before.
"""

import io

import jax
import numpy as np


def copy_to_device(compiled: jax.stages.Compiled, device) -> jax.stages.Compiled | None:
    """``compiled`` (one device's program) loaded on ``device`` (same process and device
    kind), or ``None`` if the copy is not possible here."""
    try:
        from jax._src import compiler
        from jax.experimental import serialize_executable as se

        (source,) = compiled.input_shardings[0][0].device_set
        if source.device_kind != device.device_kind or source.client is not device.client:
            return None
        blob, in_tree, out_tree = se.serialize(compiled)

        class _Unpickler(se._JaxPjrtUnpickler):
            def persistent_load(self, pid):
                if pid[0] == "device":
                    return device
                if pid[0] == "exec":
                    options = compiler.get_compile_options(
                        1, 1, device_assignment=np.array([[device]]), backend=self.backend
                    )
                    return self.backend.deserialize_executable(
                        pid[1], self.execution_devices, options
                    )
                return super().persistent_load(pid)

        unloaded, args_info, no_kwargs = _Unpickler(
            io.BytesIO(blob), device.client, [device]
        ).load()
        return jax.stages.Compiled(
            unloaded.load(), [], in_tree.unflatten(args_info), out_tree, no_kwargs=no_kwargs
        )
    except Exception:  # noqa: BLE001 - any failure means: compile instead
        return None
