//! One episode of the surgical scene: the eye, the instrument moving randomly in its trocar, and
//! the microscope arm that the agent moves. This is the environment's physics and bookkeeping;
//! `crate::env` adds the rendered observation on top.
//!
//! Each episode starts with the arm at the same home pose and the marker at the centre of the
//! view (paper 3.4), or, with `instrument.start_offset_fraction`, with the arm placed so that
//! the marker starts off-centre, towards the field stop. Per control step the action shifts the
//! arm's x/y joint targets (with `microscope.latency_steps`, the action commanded that many
//! steps earlier: the queue of pending moves lives here, so the recorder and the online
//! `Environment` share it; see `super::latency`), then the physics runs `physics_substeps`
//! steps while the instrument's set-point moves; the reward is Eq. 8 measured after the step.
//! Terminated: the marker's centre left the field stop.
//! Truncated: the step limit was reached first. The two are never both true.
//!
//! The eye moves the whole scene but the microscope: its slow drift (`eye.motion_mm`) and its
//! saccades (`super::saccade`) shift the eye centre, and the retina, the trocar and the
//! instrument's set-point (relative to the eye centre) with it. Each condition that is off by
//! default draws from its own stream, so that with it off every draw and row is as before.

use super::action::ActionSet;
use super::kinematics::{rcm_joints, retina_distance_mm, sphere_point};
use super::latency::LatencyQueue;
use super::motion::InstrumentMotion;
use super::oracle::oracle_action;
use super::physics::{ArmJoints, PhysicsParams, SurgicalPhysics};
use super::saccade::{EyeSaccades, SaccadeParams};
use super::snapshot::SceneSnapshot;
use crate::dataset::{SceneParams, Split, StateRecord};
use crate::geometry::{plane_distance_mm, CameraPose, Pinhole, Point3, Vec3};
use crate::pipeline::config::SimulateConfig;
use crate::rng::{episode_rng, gaussian, uniform, unit, FoveaRng};

/// Servo bandwidth of the instrument holder, Hz: well above tremor so tremor reaches the tip.
const INSTRUMENT_SERVO_HZ: f64 = 25.0;
/// Pixels of the reference pinhole used for resolution-free visibility tests.
const REFERENCE_PX: u32 = 1024;

/// What one control step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StepOutcome {
    /// Eq. 8: minus the marker-to-field-of-view-centre distance in the retina plane, mm.
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// The tip came within the contact distance of the retina during the step.
    pub retina_contact: bool,
}

/// A running episode.
pub(crate) struct Simulation {
    cfg: SimulateConfig,
    actions: ActionSet,
    physics: SurgicalPhysics,
    motion: InstrumentMotion,
    rng: FoveaRng,
    params: SceneParams,
    reference: Pinhole,
    /// Trocar relative to the eye centre, mm.
    trocar_in_eye: Vec3,
    /// The eye centre's drift in the retina plane, mm.
    eye_offset: Vec3,
    /// The eye's saccades (None: off, the default), and their offset of the eye centre in the
    /// retina plane now, mm, added to the drift.
    saccades: Option<EyeSaccades>,
    saccade_offset: Vec3,
    /// Commanded actions (indices into `actions`) not yet in effect.
    latency: LatencyQueue<usize>,
    retina_radius_mm: f64,
    step: u32,
    time_s: f64,
    last_contact: bool,
    done: bool,
}

impl Simulation {
    /// Sets up episode `episode` of a pipeline seeded with `seed`.
    pub(crate) fn new(cfg: &SimulateConfig, seed: u64, episode: u64) -> Self {
        let mut rng = episode_rng(seed, "scene", episode);
        let retina_radius_mm = cfg.eye.radius_mm - cfg.eye.wall_thickness_mm;
        let azimuth = uniform(&mut rng, cfg.instrument.trocar_azimuth_deg).to_radians();
        let trocar_in_eye = sphere_point(
            &Point3::origin(),
            cfg.eye.radius_mm,
            cfg.instrument.trocar_polar_deg.to_radians(),
            azimuth,
        )
        .coords;
        let motion = InstrumentMotion::new(&cfg.instrument, &mut rng);
        let params = SceneParams {
            trocar_azimuth_rad: azimuth,
            tremor_hz: motion.params.tremor_hz,
            tremor_amplitude_mm: motion.params.tremor_amplitude_mm,
            wander_speed_mm_s: motion.params.wander_speed_mm_s,
        };
        let home = Point3::new(
            0.0,
            0.0,
            -retina_radius_mm + cfg.microscope.working_distance_mm,
        );
        let dt = 1.0 / (cfg.control_hz * cfg.physics_substeps as f64);
        let physics_params = PhysicsParams {
            dt_s: dt,
            arm_servo_hz: cfg.microscope.servo_hz,
            arm_travel_mm: cfg.microscope.joint_travel_mm,
            instrument_servo_hz: INSTRUMENT_SERVO_HZ,
        };
        let mut sim = Simulation {
            cfg: cfg.clone(),
            actions: ActionSet::from_config(&cfg.microscope),
            physics: SurgicalPhysics::new(
                physics_params,
                home,
                Point3::from(trocar_in_eye),
                rcm_joints(
                    &Point3::from(trocar_in_eye),
                    &Point3::new(0.0, 0.0, -retina_radius_mm + 1.0),
                ),
            ),
            motion,
            rng,
            params,
            reference: Pinhole::from_fov(
                REFERENCE_PX,
                cfg.microscope.field_of_view_deg.to_radians(),
            ),
            trocar_in_eye,
            eye_offset: Vec3::zeros(),
            saccades: SaccadeParams::of(&cfg.eye)
                .map(|p| EyeSaccades::new(p, episode_rng(seed, "eye-saccades", episode))),
            saccade_offset: Vec3::zeros(),
            latency: LatencyQueue::new(cfg.microscope.latency_steps),
            retina_radius_mm,
            step: 0,
            time_s: 0.0,
            last_contact: false,
            done: false,
        };
        // Place the instrument exactly at its starting set-point (marker centred in the view).
        let (trocar, tip) = sim.instrument_setpoint();
        sim.physics = SurgicalPhysics::new(physics_params, home, trocar, rcm_joints(&trocar, &tip));
        if let Some(fraction) = cfg.instrument.start_offset_fraction {
            let mut start = episode_rng(seed, "instrument-start", episode);
            let f = uniform(&mut start, fraction);
            let angle = std::f64::consts::TAU * unit(&mut start);
            sim.place_view_off_marker(f, angle);
        }
        sim
    }

    /// Places the arm (at rest, before the first step) so that the marker's centre images at
    /// `fraction` of the field stop's radius from the image centre, in the direction `angle_rad`
    /// from world +x. The camera looks straight down, so an image radius is a lateral offset
    /// over depth: the arm moves the camera sideways by what is missing.
    fn place_view_off_marker(&mut self, fraction: f64, angle_rad: f64) {
        let snap = self.snapshot();
        let cam = snap.camera.position();
        let m = snap.marker_centre_mm;
        let m_cfg = &self.cfg.microscope;
        // Tangent of the angle from the optical axis to the marker wanted.
        let tan = fraction
            * m_cfg.field_stop_fraction
            * (m_cfg.field_of_view_deg.to_radians() / 2.0).tan();
        let lateral = tan * (cam.z - m.z);
        let want = [
            m.x - lateral * angle_rad.cos(),
            m.y - lateral * angle_rad.sin(),
        ];
        let j = self.physics.arm_joints();
        self.physics
            .place_arm(j.x_mm + want[0] - cam.x, j.y_mm + want[1] - cam.y);
    }

    pub(crate) fn actions(&self) -> &ActionSet {
        &self.actions
    }

    /// The eye centre now: the drift, plus the saccades' offset when they are on (left out
    /// otherwise, so that a still eye's coordinates keep their exact bits, signed zeros too).
    pub(crate) fn eye_centre(&self) -> Point3 {
        match self.saccades {
            Some(_) => Point3::from(self.eye_offset + self.saccade_offset),
            None => Point3::from(self.eye_offset),
        }
    }

    /// The instrument's set-point now: trocar position and desired tip, world frame. The tip is
    /// kept inside the vitreous cavity by raising the marker if the tip would reach the retina.
    fn instrument_setpoint(&self) -> (Point3, Point3) {
        let centre = self.eye_centre();
        let trocar = centre + self.trocar_in_eye;
        let offset = self.cfg.instrument.marker_offset_mm;
        let rel = self.motion.marker_setpoint(self.time_s);
        let mut marker = centre + Vec3::new(rel.x, rel.y, -self.retina_radius_mm + rel.z);
        let mut tip = marker;
        for _ in 0..40 {
            let d = (marker - trocar).normalize();
            tip = marker + d * offset;
            if retina_distance_mm(&centre, self.retina_radius_mm, &tip) > 0.0 {
                break;
            }
            marker.z += 0.05;
        }
        (trocar, tip)
    }

    /// The camera's pose, from the arm's last link and the camera mount.
    pub(crate) fn camera(&self) -> CameraPose {
        let mount = CameraPose::looking_down(Point3::origin()).world_from_camera;
        CameraPose {
            world_from_camera: self.physics.arm_head_pose() * mount,
        }
    }

    /// The scene's geometry now.
    pub(crate) fn snapshot(&self) -> SceneSnapshot {
        let (tip, axis) = self.physics.tip_and_axis();
        let i = &self.cfg.instrument;
        SceneSnapshot {
            time_s: self.time_s,
            camera: self.camera(),
            focus_height_mm: self.physics.arm_joints().focus_mm,
            eye_centre_mm: self.eye_centre(),
            retina_radius_mm: self.retina_radius_mm,
            trocar_mm: self.physics.trocar(),
            tip_mm: tip,
            shaft_axis: axis,
            marker_centre_mm: tip + axis * i.marker_offset_mm,
            marker_radius_mm: i.marker_diameter_mm / 2.0,
            shaft_radius_mm: i.shaft_diameter_mm / 2.0,
        }
    }

    /// Where the optical axis meets the retina plane (Eq. 8's `p_arm`), mm.
    pub(crate) fn fov_centre(&self, snap: &SceneSnapshot) -> [f64; 2] {
        let cam = snap.camera;
        snap.retina_plane()
            .intersect_ray(&cam.position(), &cam.optical_axis())
            .unwrap_or([cam.position().x, cam.position().y])
    }

    /// The marker centre relative to the field-of-view centre in the retina plane (Eq. 8's
    /// `p_instrument - p_arm` as a vector), mm.
    pub(crate) fn marker_offset_mm(&self, snap: &SceneSnapshot) -> [f64; 2] {
        let m = snap.retina_plane().project(&snap.marker_centre_mm);
        let c = self.fov_centre(snap);
        [m[0] - c[0], m[1] - c[1]]
    }

    /// Eq. 8's distance for a snapshot, mm.
    pub(crate) fn centring_error_mm(&self, snap: &SceneSnapshot) -> f64 {
        plane_distance_mm(
            snap.retina_plane().project(&snap.marker_centre_mm),
            self.fov_centre(snap),
        )
    }

    /// Whether the marker centre images inside the field stop.
    pub(crate) fn marker_visible(&self, snap: &SceneSnapshot) -> bool {
        snap.camera.sees(
            &self.reference,
            self.cfg.microscope.field_stop_fraction,
            &snap.marker_centre_mm,
        )
    }

    /// The oracle's action now.
    pub(crate) fn oracle_action(&self) -> usize {
        let snap = self.snapshot();
        oracle_action(
            &self.actions,
            snap.retina_plane().project(&snap.marker_centre_mm),
            self.fov_centre(&snap),
        )
    }

    /// Start time of the instrument's latest quick move, s (None before the first): lets an
    /// evaluation time the re-centring after one.
    pub(crate) fn last_quick_move_s(&self) -> Option<f64> {
        self.motion.last_quick_move_s
    }

    pub(crate) fn is_done(&self) -> bool {
        self.done
    }

    /// Commands an action (an index into `actions()`) and advances one control step; the
    /// action takes effect now, or `microscope.latency_steps` steps later, when the action
    /// commanded then takes effect instead (none in an episode's first steps).
    /// Stepping a finished episode, or with an out-of-range action, is a programming error and
    /// panics.
    pub(crate) fn step(&mut self, action: usize) -> StepOutcome {
        assert!(!self.done, "step() on a finished episode");
        assert!(action < self.actions.len(), "action index out of range");
        if let Some(applied) = self.latency.push(action) {
            let a = self
                .actions
                .get(applied)
                .expect("checked when queued")
                .delta_mm;
            let t = self.physics.arm_target();
            self.physics.command_arm(ArmJoints {
                x_mm: t.x_mm + a[0],
                y_mm: t.y_mm + a[1],
                ..t
            });
        }
        let substeps = self.cfg.physics_substeps;
        let dt = 1.0 / (self.cfg.control_hz * substeps as f64);
        let eye = self.cfg.eye.clone();
        let mut contact = false;
        for _ in 0..substeps {
            self.time_s += dt;
            self.motion.advance(self.time_s, dt, &mut self.rng);
            if eye.motion_mm > 0.0 {
                // Ornstein-Uhlenbeck drift of the globe in the retina plane.
                let tau = eye.motion_time_constant_s.max(1e-6);
                let decay = (-dt / tau).exp();
                let kick = eye.motion_mm * (1.0 - decay * decay).sqrt();
                self.eye_offset.x = self.eye_offset.x * decay + kick * gaussian(&mut self.rng);
                self.eye_offset.y = self.eye_offset.y * decay + kick * gaussian(&mut self.rng);
            }
            if let Some(s) = self.saccades.as_mut() {
                let [x, y] = s.offset_at(self.time_s);
                self.saccade_offset = Vec3::new(x, y, 0.0);
            }
            let (trocar, tip) = self.instrument_setpoint();
            self.physics
                .command_instrument(trocar, rcm_joints(&trocar, &tip));
            self.physics.step();
            let (tip_now, _) = self.physics.tip_and_axis();
            if retina_distance_mm(&self.eye_centre(), self.retina_radius_mm, &tip_now)
                < self.cfg.instrument.contact_distance_mm
            {
                contact = true;
            }
        }
        self.step += 1;
        self.last_contact = contact;
        let snap = self.snapshot();
        let terminated = !self.marker_visible(&snap);
        let truncated = !terminated && self.step >= self.cfg.steps_per_episode;
        self.done = terminated || truncated;
        StepOutcome {
            reward: -self.centring_error_mm(&snap),
            terminated,
            truncated,
            retina_contact: contact,
        }
    }

    /// The current state as a dataset row, without the transition fields (action, reward,
    /// terminated, truncated), which the caller fills once the step is taken.
    pub(crate) fn state_record(&self, episode: u32, split: Split) -> StateRecord {
        let snap = self.snapshot();
        let cam = snap.camera;
        let tip_cam = cam.to_camera(&snap.tip_mm);
        let q = cam.world_from_camera.rotation.quaternion().coords;
        let j = self.physics.arm_joints();
        let arr = |p: &Point3| [p.x, p.y, p.z];
        StateRecord {
            episode,
            step: self.step,
            time_s: self.time_s,
            split,
            marker_mm: arr(&snap.marker_centre_mm),
            tip_mm: arr(&snap.tip_mm),
            tip_camera_mm: arr(&tip_cam),
            shaft_axis: [snap.shaft_axis.x, snap.shaft_axis.y, snap.shaft_axis.z],
            trocar_mm: arr(&snap.trocar_mm),
            eye_centre_mm: arr(&snap.eye_centre_mm),
            insertion_depth_mm: (snap.trocar_mm - snap.tip_mm).norm(),
            tip_retina_distance_mm: retina_distance_mm(
                &snap.eye_centre_mm,
                snap.retina_radius_mm,
                &snap.tip_mm,
            ),
            retina_contact: self.last_contact,
            camera_mm: arr(&cam.position()),
            camera_quat: [q.w, q.x, q.y, q.z],
            arm_joints: [j.x_mm, j.y_mm, j.focus_mm, j.tilt_rad],
            fov_centre_mm: self.fov_centre(&snap),
            centring_error_mm: self.centring_error_mm(&snap),
            marker_visible: self.marker_visible(&snap),
            action: None,
            action_random: None,
            reward: None,
            terminated: false,
            truncated: false,
            oracle_action: self.oracle_action() as u8,
            params: self.params,
        }
    }
}

/// Rebuilds the geometric snapshot a state row describes (the render stage uses it).
pub(crate) fn snapshot_from_record(cfg: &SimulateConfig, r: &StateRecord) -> SceneSnapshot {
    let p = |a: [f64; 3]| Point3::new(a[0], a[1], a[2]);
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        r.camera_quat[0],
        r.camera_quat[1],
        r.camera_quat[2],
        r.camera_quat[3],
    ));
    SceneSnapshot {
        time_s: r.time_s,
        camera: CameraPose {
            world_from_camera: crate::geometry::Iso3::from_parts(p(r.camera_mm).coords.into(), q),
        },
        focus_height_mm: r.arm_joints[2],
        eye_centre_mm: p(r.eye_centre_mm),
        retina_radius_mm: cfg.eye.radius_mm - cfg.eye.wall_thickness_mm,
        trocar_mm: p(r.trocar_mm),
        tip_mm: p(r.tip_mm),
        shaft_axis: Vec3::new(r.shaft_axis[0], r.shaft_axis[1], r.shaft_axis[2]),
        marker_centre_mm: p(r.marker_mm),
        marker_radius_mm: cfg.instrument.marker_diameter_mm / 2.0,
        shaft_radius_mm: cfg.instrument.shaft_diameter_mm / 2.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The arm's x/y targets after each of `actions`, with `latency_steps`.
    fn arm_targets(latency_steps: u32, actions: &[usize]) -> Vec<[f64; 2]> {
        let mut c = SimulateConfig::with_defaults(1, 20);
        c.microscope.latency_steps = latency_steps;
        let mut sim = Simulation::new(&c, 4, 0);
        actions
            .iter()
            .map(|&a| {
                sim.step(a);
                let t = sim.physics.arm_target();
                [t.x_mm, t.y_mm]
            })
            .collect()
    }

    #[test]
    fn a_commanded_move_takes_effect_after_the_latency() {
        let actions = [0, 1, 2, 3, 0, 0, 1, 2];
        let now = arm_targets(0, &actions);
        assert_ne!(
            now[0],
            [0.0, 0.0],
            "without latency the first move is made at once"
        );
        let late = arm_targets(2, &actions);
        assert_eq!(
            &late[..2],
            &[[0.0, 0.0]; 2],
            "nothing was commanded before the episode"
        );
        assert_eq!(&late[2..], &now[..actions.len() - 2]);
    }

    #[test]
    #[should_panic(expected = "action index out of range")]
    fn an_unknown_action_is_refused_when_commanded_not_when_applied() {
        let mut c = SimulateConfig::with_defaults(1, 20);
        c.microscope.latency_steps = 3;
        Simulation::new(&c, 4, 0).step(9);
    }
}
