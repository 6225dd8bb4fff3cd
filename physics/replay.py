"""A Warp launch recorded once and replayed on torch tensors: the one way aiflow launches a kernel at control rate.

``wp.launch`` converts every argument on every call (``wp.from_torch`` per tensor, type checks, argument packing),
which costs tens of microseconds in Python, more than small kernels take to run. A :class:`RecordedLaunch` packs
the arguments once (``wp.launch(..., record_cmd=True)``) and replays the packed launch; before each replay only the
arguments that change are swapped in as ctypes:

- arrays as Warp array descriptors (``array_t``) of the call's tensors (:func:`array_descriptor`, or a cached one
  per address, shape and strides: :func:`cached_descriptor`; a descriptor made once can also be re-pointed by
  setting its ``data``, as the simulator does for its chunks);
- scalars, re-set only when they differ from the last replay;
- the launch dimension, when it changes.

On CUDA the replay runs on torch's current stream, so kernels and torch ops on the shared buffers stay ordered.
The caller keeps the tensors alive while the launch runs (descriptors hold no reference).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Sequence

import torch
import warp as wp

__all__ = ["CPU_CAPTURE_LOCK", "RecordedLaunch", "array_descriptor", "cached_descriptor", "scoped_capture"]

#: Warp's CPU graph capture is one process-wide state: while a thread captures (``wp.capture_begin(device="cpu")``
#: .. ``capture_end``), a CPU launch or graph replay from another thread fails ("cannot replay a CPU graph while a
#: CPU graph capture is recording"), lands in the graph being recorded, or crashes the process. Every capture in
#: aiflow holds this lock (:func:`scoped_capture`), and so does every call of the discrete flat-kernel step (its
#: replays are microseconds); the MPPI graphs replayed on rollout threads do not (they run in parallel by design,
#: between the controller's captures on its own thread). Re-entrant: a capture may start inside a locked call.
CPU_CAPTURE_LOCK = threading.RLock()


@contextlib.contextmanager
def scoped_capture(device="cpu") -> Iterator[wp.ScopedCapture]:
    """``wp.ScopedCapture(device=device)`` holding :data:`CPU_CAPTURE_LOCK`: the launches inside are recorded into
    a graph (the yielded capture's ``graph`` after the block), with no other thread's capture or locked call in
    between. aiflow's captures go through it, but for the discrete flat kernel's, which holds the lock itself
    around its fallback to a recorded launch where no CPU capture is possible."""
    with CPU_CAPTURE_LOCK, wp.ScopedCapture(device=device) as capture:
        yield capture


_ARRAY_DESCRIPTOR = None


def array_descriptor(tensor: torch.Tensor):
    """Warp array descriptor (``array_t``) of a tensor (any strides, byte strides from its element size), without
    ``wp.from_torch``'s gradient handling (replayed launches are forward only); it holds no reference to
    ``tensor``."""
    global _ARRAY_DESCRIPTOR
    if _ARRAY_DESCRIPTOR is None:  # the descriptor class of Warp's public return_ctype path
        _ARRAY_DESCRIPTOR = type(wp.from_torch(torch.zeros(1), return_ctype=True))
    size = tensor.element_size()
    strides = [size * s for s in tensor.stride()]
    return _ARRAY_DESCRIPTOR(tensor.data_ptr(), 0, tensor.dim(), tensor.shape, strides)


#: descriptors by (address, shape, strides, element size): a descriptor is fully defined by these, so a cached one
#: is valid for any tensor that has them (persistent buffers, such as a controller's plan, hit every call)
_DESCRIPTORS: dict[tuple, object] = {}


def cached_descriptor(tensor: torch.Tensor):
    """:func:`array_descriptor` of ``tensor``, cached by its address, shape, strides and element size (at most 512
    kept)."""
    key = (tensor.data_ptr(), tensor.shape, tensor.stride(), tensor.element_size())
    found = _DESCRIPTORS.get(key)
    if found is None:
        if len(_DESCRIPTORS) > 512:
            _DESCRIPTORS.clear()
        found = _DESCRIPTORS[key] = array_descriptor(tensor)
    return found


class RecordedLaunch:
    """``wp.launch(kernel, dim, inputs, outputs, device)`` recorded, not run; :meth:`run` replays it.

    Parameters
    ----------
    kernel : the Warp kernel.
    dim : the launch dimension (an int or a tuple), changed later with :meth:`set_dim`.
    inputs, outputs : the kernel's arguments as ``wp.launch`` takes them (Warp arrays, scalars); they fix the
        argument types and positions (inputs first, then outputs) that the setters address by index.
    device : the Warp device.
    """

    def __init__(self, kernel, dim, inputs: Sequence, outputs: Sequence = (), device=None) -> None:
        self.launch = wp.launch(kernel, dim=dim, inputs=list(inputs), outputs=list(outputs), device=device,
                                record_cmd=True)  # fmt: skip
        self.dim = dim
        self._scalars: dict[int, object] = {}

    def set_dim(self, dim) -> None:
        """Replay over ``dim`` threads from now on (a no-op when it is the current one)."""
        if dim != self.dim:
            self.launch.set_dim(dim)
            self.dim = dim

    def set_arrays(self, start: int, descriptors: Sequence) -> None:
        """Arguments ``start, start + 1, ..`` become these array descriptors (ctypes)."""
        for index, descriptor in enumerate(descriptors, start=start):
            self.launch.set_param_at_index_from_ctype(index, descriptor)

    def set_scalars(self, start: int, values: Sequence) -> None:
        """Arguments ``start, start + 1, ..`` become these scalars (each re-set only when it changed)."""
        for index, value in enumerate(values, start=start):
            if index not in self._scalars or self._scalars[index] != value:
                self.launch.set_param_at_index_from_ctype(index, value)
                self._scalars[index] = value

    def run(self, torch_device: torch.device | None = None) -> None:
        """Replay the launch: on torch's current stream of ``torch_device`` when it is a CUDA device, else on this
        thread (a Warp CPU kernel runs on the thread that launches it)."""
        if torch_device is not None and torch_device.type == "cuda":
            self.launch.launch(wp.stream_from_torch(torch.cuda.current_stream(torch_device)))
        else:
            self.launch.launch()
