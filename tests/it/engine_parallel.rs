//! Independent stages run at the same time on the one pool, and the outputs do not depend on
//! it: two simulate -> render branches give the same files with one thread or three.

use crate::common;

use fovea::engine::{run, RunOptions};
use fovea::pipeline::parse;

fn two_branches(threads: usize) -> String {
    common::tiny("branches", &[&format!("threads={threads}")])
}

#[test]
fn independent_stages_run_together_and_the_files_do_not_depend_on_it() {
    let roots = [common::scratch("parallel-1"), common::scratch("parallel-3")];
    for (root, threads) in roots.iter().zip([1, 3]) {
        let p = parse(&two_branches(threads), "b.yaml").unwrap();
        let opts = RunOptions {
            root: root.to_path_buf(),
            lock_path: Some(root.join("b.lock.yaml")),
            ..RunOptions::default()
        };
        let report = run(std::slice::from_ref(&p), &opts).unwrap();
        assert_eq!(
            report.waves,
            [
                vec!["branches/sim_a".to_string(), "branches/sim_b".to_string()],
                vec!["branches/ren_a".to_string(), "branches/ren_b".to_string()],
            ]
        );
        let again = run(&[p], &opts).unwrap();
        assert!(again.waves.is_empty(), "all up to date");
    }
    for stage in ["sim_a", "sim_b", "ren_a", "ren_b"] {
        for split in ["train", "val", "test"] {
            let f = format!("datasets/branches/{stage}/{split}.parquet");
            let a = std::fs::read(roots[0].join(&f)).unwrap();
            let b = std::fs::read(roots[1].join(&f)).unwrap();
            assert!(a == b, "{f} depends on the thread count or on scheduling");
        }
    }
    // The lock files agree too (they hold no timings).
    let lock = |i: usize| std::fs::read_to_string(roots[i].join("b.lock.yaml")).unwrap();
    assert_eq!(lock(0), lock(1));
}
