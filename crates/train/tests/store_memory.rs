//! Training reads frames with `pread`, not through the mapping: after every frame of a
//! 300 MB store has been gathered, this process's resident memory has not grown with
//! the store. (Mapped pages a process touches count as its RSS; read pages do not.)
//! Alone in its binary, so that no other test's allocations move the measurement.

use coinbench_core::TaskSpec;
use coinbench_demos::store::gather_frames;
use coinbench_train::bench::write_synthetic_store;
use tch::Device;

fn rss_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

#[test]
fn gathering_every_frame_of_a_store_leaves_resident_memory_flat() {
    let dir = tempfile::tempdir().unwrap();
    let spec = TaskSpec::load("dmc-walker-walk").unwrap();
    let store = write_synthetic_store(&dir.path().join("store"), &spec, 2000, 500).unwrap();
    let store_bytes = (store.num_frames() * store.frame_bytes()) as u64;
    assert!(store_bytes > 290_000_000, "{store_bytes}");

    let indices: Vec<usize> = (0..store.num_frames()).collect();
    // Bring the allocator to its steady state (freed batch buffers stay resident in
    // malloc's heap) with a few batches before the baseline.
    for chunk in indices[..960].chunks(96) {
        let _ = gather_frames(&store, chunk, Device::Cpu);
    }
    let before = rss_bytes();
    let mut checksum = 0i64;
    for chunk in indices.chunks(96) {
        let batch = gather_frames(&store, chunk, Device::Cpu);
        assert_eq!(batch.size()[0], chunk.len() as i64);
        checksum += batch.get(0).get(0).get(0).get(0).int64_value(&[]);
    }
    let grown = rss_bytes().saturating_sub(before);
    assert!(checksum > 0, "random pixels are not all zero");
    assert!(
        grown < store_bytes / 5,
        "resident memory grew by {grown} bytes over a pass of a {store_bytes}-byte store: frames are being read through the mapping"
    );
}
