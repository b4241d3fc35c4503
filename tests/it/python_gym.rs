//! The `fovea` Python package (python/, built into the test venv by `scripts/test-deps`) on a
//! tiny pipeline: Gymnasium's own `check_env` passes; the same seed gives the same frames and
//! rewards from Python as from the library's `fovea::gym::Env`; `fovea.evaluate` with the oracle
//! written in Python reproduces the evaluate stage's oracle (metrics and prediction rows); and
//! bad arguments raise `fovea.FoveaError` with fovea's message, never a panic (a pyo3
//! `PanicException` is not an `Exception`, so it would end the script and fail the test).

use crate::common;

use fovea::engine::run_pipeline;
use fovea::gym::{Env, EnvSpec};
use serde_json::Value;
use std::process::Command;
use std::sync::Arc;

/// The frames fixture with a tabular train stage and an evaluate stage of the label-free
/// policies.
fn pipeline() -> String {
    common::tiny(
        "frames",
        &[
            "name=pytiny",
            "seed=11",
            "threads=2",
            "stages.simulate.episodes=8",
            "stages.simulate.steps_per_episode=8",
            "stages.simulate.splits={train: 0.5, val: 0.25, test: 0.25}",
            "stages.learn={kind: train, inputs: [simulate, render], agent: tabular, episodes: 3}",
            "stages.evaluate={kind: evaluate, inputs: [simulate, render], episodes: 3, \
             steps_per_episode: 10, bootstrap_resamples: 20, \
             policies: {oracle: {kind: oracle}, random: {kind: random}}}",
        ],
    )
}

/// The actions both sides play from episode `FIRST`'s first frame.
const ACTIONS: [i64; 7] = [0, 2, 1, 3, 3, 0, 2];
const FIRST: u32 = 5;

const SCRIPT: &str = r#"
import json, sys, warnings
import numpy as np
import pyarrow.parquet as pq
import fovea
from gymnasium.utils.env_checker import check_env

pipeline, root, out, actions, first = sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4]), int(sys.argv[5])
report = {}

with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    check_env(fovea.make_env(pipeline, seed=first))
report["check_env_warnings"] = [str(w.message) for w in caught]

env = fovea.make_env(pipeline, split="train", seed=first)
obs, info = env.reset()
assert obs.dtype == np.uint8 and obs.shape == (24, 24, 3), (obs.dtype, obs.shape)
frames, rewards, ends, oracle = [obs.tobytes()], [], [], [info["oracle_action"]]
for a in actions:
    obs, r, term, trunc, info = env.step(a)
    frames.append(obs.tobytes()); rewards.append(r); ends.append([term, trunc])
    oracle.append(info["oracle_action"])
    if term or trunc:
        break
assert np.array_equal(env.render(), obs)
open(out + "/python_frames.bin", "wb").write(b"".join(frames))
# As raw little-endian f64: a decimal round trip through serde_json is not exact.
open(out + "/python_rewards.bin", "wb").write(np.asarray(rewards, "<f8").tobytes())
report.update(rewards=rewards, ends=ends, oracle=oracle, episode=info["episode_index"],
              offset_mm=info["marker_offset_mm"].tolist(), actions=env.action_names)

# A batch: environment i starts at episode first + i, as make_env(seed=first + i) does.
venv = fovea.make_vector_env(3, pipeline, seed=first)
vobs, vinfo = venv.reset()
report["vector_first_frames"] = [
    bool(np.array_equal(vobs[i], fovea.make_env(pipeline, seed=first + i).reset()[0])) for i in range(3)]
report["vector_episodes"] = vinfo["episode_index"].tolist()
vobs, vr, vterm, vtrunc, vinfo = venv.step(np.array(actions[:3]))
report["vector_step"] = [vr.tolist()[0], bool(np.array_equal(vobs[0], np.frombuffer(frames[1], np.uint8).reshape(24, 24, 3)))]

res = fovea.evaluate(lambda frames, labels: labels["oracle_action"], pipeline=pipeline,
                     out=out + "/oracle", root=root, name="oracle", with_labels=True)
report["evaluate"] = {k: str(v) for k, v in res.items()}
ours = pq.read_table(out + "/oracle/predictions.parquet").to_pylist()
stage = [r for r in pq.read_table(root + "/datasets/pytiny/evaluate/predictions.parquet").to_pylist()
         if r["policy"] == "oracle"]
report["prediction_rows"] = [len(ours), len(stage)]
report["predictions_equal"] = ours == stage

def message(f):
    try:
        f()
    except fovea.FoveaError as e:
        return str(e)
    return None

def stepped(env, a):
    env.reset()
    return env.step(a)

report["errors"] = {
    "unknown_key": message(lambda: fovea.make_env(pipeline, overrides={"stages.render.nope": 1})),
    "bad_value": message(lambda: fovea.make_env(pipeline, overrides={"stages.render.resolution": -3})),
    "unknown_stage": message(lambda: fovea.make_env(pipeline, stage="nope")),
    "split": message(lambda: fovea.make_env(pipeline, split="dev")),
    "action": message(lambda: stepped(fovea.make_env(pipeline), 7)),
    "float_action": message(lambda: stepped(fovea.make_env(pipeline), 1.5)),
    "vector_action": message(lambda: (venv.reset(), venv.step(np.array([0, 4, 0])))),
    "policy_action": message(lambda: fovea.evaluate(lambda f: np.full(len(f), 9), pipeline=pipeline,
                                                     out=out + "/bad", root=root)),
    "missing_render": message(lambda: fovea.evaluate(lambda f: np.zeros(len(f), int), pipeline=pipeline,
                                                      out=out + "/bad", root=out + "/nowhere")),
    # Issue 26: out-of-range integers are fovea's error, not pyo3's OverflowError.
    "huge_seed": message(lambda: fovea.make_env(pipeline).reset(seed=2**64)),
    "negative_seed": message(lambda: fovea.make_env(pipeline, seed=-1)),
    "text_seed": message(lambda: fovea.make_env(pipeline).reset(seed="three")),
    "huge_action": message(lambda: stepped(fovea.make_env(pipeline), -2**70)),
    "no_envs": message(lambda: fovea.make_vector_env(0, pipeline)),
    # 200,000 environments once aborted the interpreter on allocation; now refused up front.
    "too_many_envs": message(lambda: fovea.make_vector_env(200_000, pipeline)),
    "bad_override": message(lambda: fovea.make_env(pipeline, overrides={"stages.render.resolution": object()})),
}

# close() frees the scenes: a call after it is refused, a second close() does nothing.
env = fovea.make_env(pipeline)
env.reset()
env.close()
env.close()
report["errors"]["closed_step"] = message(lambda: env.step(0))
report["errors"]["closed_reset"] = message(lambda: env.reset())
venv = fovea.make_vector_env(2, pipeline)
venv.reset()
report["vector_memory_bytes"] = venv.memory_bytes
venv.close()
venv.close()
report["errors"]["closed_vector_step"] = message(lambda: venv.step(np.array([0, 0])))

class Boom(Exception):
    pass

def explode(frames):
    raise Boom("the policy's own error")

try:
    fovea.evaluate(explode, pipeline=pipeline, out=out + "/bad", root=root)
    report["policy_exception"] = None
except Boom as e:
    report["policy_exception"] = str(e)
print(json.dumps(report))
"#;

/// `v` without the keys that name who made it (the policy's kind: `external` from Python).
fn without_kind(v: &Value) -> Value {
    let mut v = v.clone();
    if let Some(m) = v.as_object_mut() {
        m.remove("kind");
    }
    v
}

fn read_json(path: &std::path::Path) -> Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

#[test]
fn the_python_package_is_fovea_seen_from_gymnasium() {
    let dir = common::scratch("python-gym");
    let file = dir.join("pytiny.yaml");
    std::fs::write(&file, pipeline()).unwrap();
    let p = fovea::gym::load_pipeline(&file, &[]).unwrap();
    run_pipeline(&p, &dir, true, false).unwrap();

    // The library's frames for the same seed and actions.
    let spec = Arc::new(EnvSpec::new(&p, "train", None, false).unwrap());
    let mut env = Env::new(spec, FIRST, 1);
    let mut frames = env.reset(None).unwrap().rgb;
    let mut rewards = Vec::new();
    for &a in &ACTIONS {
        let s = env.step(a).unwrap();
        frames.extend(&s.observation.rgb);
        rewards.push(s.reward_mm);
        if s.terminated || s.truncated {
            break;
        }
    }

    let out = dir.join("py");
    std::fs::create_dir_all(&out).unwrap();
    let run = Command::new(common::python())
        .arg("-c")
        .arg(SCRIPT)
        .arg(&file)
        .arg(&*dir)
        .arg(&out)
        .arg(serde_json::to_string(&ACTIONS).unwrap())
        .arg(FIRST.to_string())
        .output()
        .expect("start python");
    assert!(
        run.status.success(),
        "python failed ({}):\n{}\n{}",
        run.status,
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let r: Value = serde_json::from_slice(&run.stdout).expect("the script's JSON report");

    assert_eq!(r["check_env_warnings"], serde_json::json!([]), "{r:#}");
    let py_frames = std::fs::read(out.join("python_frames.bin")).unwrap();
    assert_eq!(py_frames.len(), frames.len());
    assert!(
        py_frames == frames,
        "Python's frames differ from the library's"
    );
    let py_rewards: Vec<f64> = std::fs::read(out.join("python_rewards.bin"))
        .unwrap()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(py_rewards, rewards, "rewards in mm, bit for bit");
    assert_eq!(r["episode"], FIRST);
    assert_eq!(
        r["actions"],
        serde_json::json!(["fov_plus_x", "fov_minus_x", "fov_plus_y", "fov_minus_y"])
    );
    assert_eq!(
        r["vector_first_frames"],
        serde_json::json!([true, true, true])
    );
    assert_eq!(r["vector_episodes"], serde_json::json!([5, 6, 7]));
    let vector_reward = r["vector_step"][0].as_f64().unwrap();
    assert!(
        (vector_reward - rewards[0]).abs() < 1e-12,
        "{vector_reward}"
    );
    assert_eq!(r["vector_step"][1], true);

    // The oracle written in Python scores what the stage's oracle scores, row for row.
    let stage = read_json(&dir.join("datasets/pytiny/evaluate/metrics.json"));
    let ours = read_json(&out.join("oracle/metrics.json"));
    assert_eq!(ours["policies"]["oracle"]["kind"], "external");
    assert_eq!(
        without_kind(&ours["policies"]["oracle"]),
        without_kind(&stage["policies"]["oracle"])
    );
    assert_eq!(ours["open_loop"]["oracle"], stage["open_loop"]["oracle"]);
    assert!(ours["open_loop"]["oracle"].is_object(), "open loop ran");
    for k in [
        "test_scenes",
        "config_hash",
        "stage_hash",
        "seed",
        "actions",
        "definitions",
    ] {
        assert_eq!(ours[k], stage[k], "{k}");
    }
    assert_eq!(r["predictions_equal"], true, "{}", r["prediction_rows"]);
    assert!(r["prediction_rows"][0].as_u64().unwrap() > 30);

    let e = &r["errors"];
    let has = |k: &str, what: &[&str]| {
        let m = e[k]
            .as_str()
            .unwrap_or_else(|| panic!("{k}: no FoveaError: {e:#}"));
        for w in what {
            assert!(m.contains(w), "{k}: {m:?} lacks {w:?}");
        }
    };
    has("unknown_key", &["stages.render.nope", "no such field"]);
    has("bad_value", &["stages.render.resolution"]);
    has("unknown_stage", &["no stage \"nope\""]);
    has(
        "split",
        &["split \"dev\"", "\"train\"", "\"val\"", "\"test\""],
    );
    has("action", &["action 7", "4 actions"]);
    has("float_action", &["1.5"]);
    has("vector_action", &["action 4"]);
    has("policy_action", &["action 9", "4 actions"]);
    has("missing_render", &["test.parquet is missing"]);
    has(
        "huge_seed",
        &["seed 18446744073709551616", "0..=4294967295"],
    );
    has("negative_seed", &["seed -1"]);
    has("text_seed", &["seed 'three'"]);
    has(
        "huge_action",
        &["action -1180591620717411303424", "4 actions"],
    );
    has("no_envs", &["0 environments"]);
    has(
        "too_many_envs",
        &["200000 environments", "GiB", "use at most"],
    );
    has("bad_override", &["stages.render.resolution"]);
    for k in ["closed_step", "closed_reset", "closed_vector_step"] {
        has(k, &["closed"]);
    }
    // Two 24 px environments: the estimate is per environment, linear in the pixels.
    let bytes = r["vector_memory_bytes"].as_u64().unwrap();
    assert_eq!(bytes, 2 * (230_000 + 280 * 24 * 24), "{bytes}");
    assert_eq!(r["policy_exception"], "the policy's own error");
}
