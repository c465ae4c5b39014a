//! Which EGL device a worker renders on (python/coinbench_envs/egl_devices.py): the
//! run's GPUs as `CUDA_VISIBLE_DEVICES` shows them, matched to EGL's own list by the
//! CUDA number each EGL device reports; and this machine's real EGL list.

use coinbench_sim::python::with_python;
use pyo3::prelude::*;

/// `egl_device_for(index, cuda_visible, egl_cuda)`, through the embedded interpreter.
fn egl_device(index: usize, cuda_visible: Option<&str>, egl_cuda: &[Option<i64>]) -> Option<String> {
    with_python(|py| {
        let module = py.import("coinbench_envs.egl_devices")?;
        module.call_method1("egl_device_for", (index, cuda_visible, egl_cuda.to_vec()))?.extract()
    })
    .unwrap()
}

#[test]
fn workers_render_on_the_runs_gpus_by_the_cuda_number_egl_reports() {
    // Mesa only (a CPU machine): MuJoCo chooses, as before.
    assert_eq!(egl_device(0, None, &[None]), None);
    assert_eq!(egl_device(0, None, &[]), None);
    // Unset: every GPU, workers in turn, in CUDA's order whatever EGL's order is.
    let machine = [Some(1), None, Some(0)];
    let on = |index, visible| egl_device(index, visible, &machine);
    assert_eq!((on(0, None), on(1, None), on(2, None)), (Some("2".into()), Some("0".into()), Some("2".into())));
    // No GPU for the run: "", "-1", and a list that starts with an entry naming none.
    for none in ["", "-1", "-1,0", " ,1"] {
        assert_eq!(egl_device(0, Some(none), &[None]), None, "{none:?}");
        assert_eq!(egl_device(0, Some(none), &machine), None, "{none:?}: EGL lists GPUs the run was not given");
    }
    // `3,5` as NVIDIA's EGL lists it there: only those two, numbered 0 and 1 as CUDA
    // numbers them in the run (Mesa's device first, EGL's order reversed).
    let filtered = [None, Some(1), Some(0)];
    assert_eq!(egl_device(0, Some("3,5"), &filtered), Some("2".into()), "the run's cuda:0 (physical GPU 3)");
    assert_eq!(egl_device(1, Some("3,5"), &filtered), Some("1".into()));
    assert_eq!(egl_device(0, Some("3,-1,5"), &[Some(0)]), Some("0".into()), "CUDA stops at -1: one GPU");
    // An EGL that lists every GPU by the machine's numbers: the run's are those named.
    let all: Vec<Option<i64>> = [7, 6, 5, 4, 3, 2, 1, 0].into_iter().map(Some).collect();
    assert_eq!(egl_device(0, Some("3,5"), &all), Some("4".into()), "physical GPU 3 is EGL device 4");
    assert_eq!(egl_device(1, Some("3,5"), &all), Some("2".into()));
    assert_eq!(egl_device(2, Some("3,5"), &all), Some("4".into()));
    // UUIDs: matched where EGL lists only the run's GPUs; otherwise MuJoCo chooses.
    let uuid = "GPU-8f6a1c2e-0b7d-4f39-9a51-3c2d1e0f4b6a";
    assert_eq!(egl_device(0, Some(uuid), &[None, Some(0)]), Some("1".into()));
    assert_eq!(egl_device(0, Some(&format!("{uuid},MIG-1a2b")), &[Some(1), Some(0)]), Some("1".into()));
    assert_eq!(egl_device(0, Some(uuid), &all), None);
}

#[test]
fn this_machines_egl_list_is_read_and_a_machine_without_nvidia_keeps_mujocos_choice() {
    let (numbers, chosen): (Vec<Option<i64>>, Option<String>) = with_python(|py| {
        let numbers = py.import("coinbench_envs.egl_devices")?.call_method0("egl_cuda_devices")?.extract()?;
        let chosen = py.import("coinbench_envs.vector")?.call_method1("_egl_device_of", (0,))?.extract()?;
        Ok((numbers, chosen))
    })
    .unwrap();
    assert!(!numbers.is_empty(), "EGL lists at least Mesa's device here (the sim tests render through it)");
    let nvidia = std::fs::read_dir("/dev")
        .unwrap()
        .flatten()
        .any(|e| e.file_name().to_string_lossy().strip_prefix("nvidia").is_some_and(|n| n.parse::<u32>().is_ok()));
    if !nvidia {
        assert!(numbers.iter().all(Option::is_none), "no NVIDIA GPU, yet EGL reports CUDA devices: {numbers:?}");
        if std::env::var_os("MUJOCO_EGL_DEVICE_ID").is_none() {
            assert_eq!(chosen, None, "a CPU machine leaves the device to MuJoCo, as before");
        }
    }
}
