"""Which EGL device a simulator worker renders on.

`MUJOCO_EGL_DEVICE_ID` is an index into EGL's own device list (`eglQueryDevicesEXT`):
MuJoCo's and dm_control's EGL code check it against that list's length and use that
entry. EGL's order is not CUDA's, and a run may be given only some of the machine's
GPUs (`CUDA_VISIBLE_DEVICES`, set by the sweep's pool or by Slurm's `--gres`). So each
worker renders on one of the run's GPUs, found by the CUDA device number NVIDIA's EGL
reports for each of its devices (`EGL_NV_device_cuda`); a machine without such a device
(Mesa's llvmpipe, surfaceless) leaves the choice to MuJoCo, as before."""

import ctypes
import ctypes.util
import functools

EGL_CUDA_DEVICE_NV = 0x323A


def cuda_visible_entries(cuda_visible):
    """The GPUs CUDA shows a process whose `CUDA_VISIBLE_DEVICES` is `cuda_visible`, as
    that list names them (an index `3`, or a UUID `GPU-…` / `MIG-…`); None when it is
    unset (every GPU). CUDA reads the list up to its first entry that names no device,
    so `""` and `-1` show none and `0,-1,1` shows only GPU 0."""
    if cuda_visible is None:
        return None
    entries = []
    for entry in cuda_visible.split(","):
        entry = entry.strip()
        if not (entry.isdigit() or entry.startswith(("GPU-", "MIG-"))):
            break
        entries.append(entry)
    return entries


def egl_device_for(index, cuda_visible, egl_cuda):
    """The `MUJOCO_EGL_DEVICE_ID` of worker `index` (a string), or None to leave MuJoCo's
    choice. `cuda_visible` is `CUDA_VISIBLE_DEVICES` (None: unset); `egl_cuda` has, for
    each device in EGL's order, the CUDA device number it reports, or None for a device
    that is no CUDA GPU. Workers take the run's GPUs in turn, in CUDA's order, so worker
    0 renders on the run's cuda:0 (with `CUDA_VISIBLE_DEVICES=3,5`: physical GPU 3).

    NVIDIA's EGL lists only the GPUs CUDA_VISIBLE_DEVICES shows, numbered as CUDA
    numbers them in the process (0 is the first of the list). Where EGL lists more CUDA
    GPUs than the run has, its numbers are the machine's: the run's are then those
    CUDA_VISIBLE_DEVICES names by index, in its order (by UUID they cannot be matched:
    MuJoCo chooses)."""
    gpus = [(number, egl_index) for egl_index, number in enumerate(egl_cuda) if number is not None and number >= 0]
    entries = cuda_visible_entries(cuda_visible)
    if entries is None or len(gpus) <= len(entries):
        run_gpus = [egl_index for _, egl_index in sorted(gpus)]
    else:
        by_number = dict(gpus)
        named = [int(e) for e in entries if e.isdigit()]
        run_gpus = [by_number[n] for n in named if n in by_number] if len(named) == len(entries) else []
    if not run_gpus:
        return None
    return str(run_gpus[index % len(run_gpus)])


@functools.lru_cache(maxsize=None)
def egl_cuda_devices():
    """For each device EGL lists, the CUDA device number it reports
    (`eglQueryDeviceAttribEXT(EGL_CUDA_DEVICE_NV)`), or None (Mesa's devices); empty
    where libEGL or its device extensions are missing. Lists devices only: no display is
    opened and no context made."""
    try:
        egl = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
    except OSError:
        return ()
    get_proc = egl.eglGetProcAddress
    get_proc.restype = ctypes.c_void_p
    get_proc.argtypes = [ctypes.c_char_p]
    devices_fn, attrib_fn = get_proc(b"eglQueryDevicesEXT"), get_proc(b"eglQueryDeviceAttribEXT")
    if not devices_fn or not attrib_fn:
        return ()
    query_devices = ctypes.CFUNCTYPE(
        ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
    )(devices_fn)
    # EGLAttrib is intptr_t.
    query_attrib = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_ssize_t))(
        attrib_fn
    )
    count = ctypes.c_int(0)
    if not query_devices(0, None, ctypes.byref(count)) or count.value <= 0:
        return ()
    devices = (ctypes.c_void_p * count.value)()
    if not query_devices(count.value, devices, ctypes.byref(count)):
        return ()
    numbers = []
    for device in devices[: count.value]:
        number = ctypes.c_ssize_t(-1)
        numbers.append(number.value if query_attrib(device, EGL_CUDA_DEVICE_NV, ctypes.byref(number)) else None)
    return tuple(numbers)
