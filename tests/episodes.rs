//! Reading episodes: the reference's JSON and HDF5 agree, dataset folders, damaged files.

mod common;

use vcdn::data::dataset::Dataset;
use vcdn::data::episode::Episode;
use vcdn::data::relation::RelationKind;

#[test]
fn reference_json_and_hdf5_hold_the_same_numbers() {
    let Some(reference) = common::reference_dir("reference episode formats") else {
        return;
    };
    for n in 0..5 {
        let json = Episode::read(&reference.join(format!("ball/demo/{n}.json"))).unwrap();
        let h5 = Episode::read(&reference.join(format!("ball/demo/{n}.h5"))).unwrap();
        assert_eq!((json.num_frames(), json.num_balls()), (500, 5));
        assert_eq!((h5.num_frames(), h5.num_balls()), (500, 5));
        assert_eq!(h5.radius, 6.0);
        let mut worst = 0.0f64;
        for t in 0..500 {
            for b in 0..5 {
                for k in 0..4 {
                    worst = worst.max((json.states[t][b][k] - h5.states[t][b][k]).abs());
                }
                for k in 0..2 {
                    worst = worst.max((json.actions[t][b][k] - h5.actions[t][b][k]).abs());
                }
            }
        }
        // JSON rounds to 6 decimals.
        assert!(
            worst <= 5.1e-7,
            "episode {n}: JSON and HDF5 differ by {worst}"
        );
        for (a, b) in json.relations.iter().zip(&h5.relations) {
            assert_eq!((a.i, a.j, a.kind), (b.i, b.j, b.kind));
            assert!((a.param - b.param).abs() <= 5.1e-7);
        }
    }
    // Spot values read off the files with h5py.
    let h5 = Episode::read(&reference.join("ball/demo/0.h5")).unwrap();
    assert_eq!(h5.relations[1].kind, RelationKind::Spring);
    assert!((h5.relations[1].param - 92.36464728).abs() < 1e-6);
    assert!((h5.states[0][0][0] - 4.170011).abs() < 1e-5);
}

#[test]
fn a_reference_dataset_folder_lists_its_episodes() {
    let Some(reference) = common::reference_dir("reference dataset folder") else {
        return;
    };
    let ds = Dataset::open(&reference.join("ball/demo")).unwrap();
    let indices: Vec<usize> = ds.train.iter().map(|e| e.index).collect();
    assert_eq!(indices, vec![0, 1, 2, 3, 4]);
    assert!(ds
        .train
        .iter()
        .all(|e| e.path.extension().unwrap() == "json" && e.frames.is_dir()));
}

#[test]
fn damaged_hdf5_files_give_format_errors() {
    let Some(reference) = common::reference_dir("damaged HDF5") else {
        return;
    };
    let bytes = std::fs::read(reference.join("ball/demo/0.h5")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (k, cut) in [0usize, 8, 100, 1000, bytes.len() / 2, bytes.len() - 10]
        .into_iter()
        .enumerate()
    {
        let path = dir.path().join(format!("{k}.h5"));
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let err = Episode::read(&path).unwrap_err().to_string();
        assert!(
            err.contains(&format!("{k}.h5")),
            "error should name the file: {err}"
        );
    }
    // Flipped bytes in the middle.
    let mut flipped = bytes.clone();
    for b in flipped.iter_mut().skip(2000).step_by(97).take(200) {
        *b ^= 0xA5;
    }
    let path = dir.path().join("flipped.h5");
    std::fs::write(&path, &flipped).unwrap();
    // Either a clean error or a validated episode: never a panic.
    let _ = Episode::read(&path);
}

#[test]
fn split_dataset_folders_are_read_as_train_and_valid() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("data");
    let out_s = out.to_str().unwrap();
    let status = common::run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "4",
            "--frames",
            "5",
            "--size",
            "32",
            "--valid-fraction",
            "0.25",
            "--out",
            out_s,
        ],
    );
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let ds = Dataset::open(&out).unwrap();
    assert_eq!(
        ds.train.iter().map(|e| e.index).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    assert_eq!(
        ds.valid.iter().map(|e| e.index).collect::<Vec<_>>(),
        vec![3]
    );
    for e in ds.all() {
        let ep = Episode::read(&e.path).unwrap();
        assert_eq!(ep.num_frames(), 5);
        assert_eq!(std::fs::read_dir(&e.frames).unwrap().count(), 5);
    }
}
