//! The rapier model of the operating scene: the microscope's articulated arm and the instrument
//! pivoting in its trocar, both driven by joint position motors.
//!
//! Why rapier: a commanded move of the microscope takes effect through joint dynamics (servo
//! lag, joint limits), not by teleporting the camera, and the instrument's set-point is tracked
//! the same way. rapier works in `f32` and glam types; this module converts at its edge and the
//! rest of fovea sees nalgebra `f64` only. Gravity is off: both robots are position-servoed with
//! gravity compensation, so gravity would only add a constant the servos cancel.
//!
//! Units: mm, s, rad. Masses are nominal (the motors are acceleration-based, so the servo
//! bandwidth is set directly in Hz and is independent of link mass).

use crate::geometry::{Iso3, Point3, Vec3};
use rapier3d::prelude::*;

use super::kinematics::{shaft_rotation, RcmJoints};

/// Servo gains for a natural frequency (Hz) and damping ratio (acceleration-based motor).
fn gains(natural_hz: f64, damping_ratio: f64) -> (f32, f32) {
    let w = std::f64::consts::TAU * natural_hz;
    ((w * w) as f32, (2.0 * damping_ratio * w) as f32)
}

fn v3(p: &Vec3) -> Vector {
    Vector::new(p.x as f32, p.y as f32, p.z as f32)
}

fn to_point(v: Vector) -> Point3 {
    Point3::new(v.x as f64, v.y as f64, v.z as f64)
}

fn to_iso(pose: &Pose) -> Iso3 {
    let q = pose.rotation;
    let rot = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q.w as f64, q.x as f64, q.y as f64, q.z as f64,
    ));
    Iso3::from_parts(to_point(pose.translation).coords.into(), rot)
}

fn quat(q: &nalgebra::UnitQuaternion<f64>) -> Rotation {
    let c = q.quaternion().coords; // (i, j, k, w)
    Rotation::from_xyzw(c.x as f32, c.y as f32, c.z as f32, c.w as f32).normalize()
}

/// A link of nominal mass and inertia, with a little damping for numerical calm.
fn link(at: Vector, rot: Rotation, mass: f32, inertia: f32) -> RigidBodyBuilder {
    RigidBodyBuilder::dynamic()
        .pose(Pose::from_parts(at, rot))
        .additional_mass_properties(MassProperties::new(
            Vector::ZERO,
            mass,
            Vector::splat(inertia),
        ))
        .linear_damping(0.5)
        .angular_damping(0.5)
        .gravity_scale(0.0)
}

/// The joints of the microscope arm that fovea drives: x and y translation of the field of
/// view, focus translation and head tilt (the paper's "last four joints").
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct ArmJoints {
    pub x_mm: f64,
    pub y_mm: f64,
    pub focus_mm: f64,
    pub tilt_rad: f64,
}

/// Tuning of the physical model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct PhysicsParams {
    /// Physics time step, s.
    pub dt_s: f64,
    /// The arm's servo natural frequency, Hz.
    pub arm_servo_hz: f64,
    /// Travel of the x and y joints from home, mm.
    pub arm_travel_mm: f64,
    /// The instrument holder's servo natural frequency, Hz (fast enough to pass tremor).
    pub instrument_servo_hz: f64,
}

/// The rapier world and the handles fovea needs.
pub(crate) struct SurgicalPhysics {
    world: PhysicsWorld,
    params: PhysicsParams,
    home_mm: Point3,
    arm_bodies: [RigidBodyHandle; 4],
    arm_joints: [ImpulseJointHandle; 4],
    trocar_body: RigidBodyHandle,
    shaft_body: RigidBodyHandle,
    rcm_joints: [ImpulseJointHandle; 3],
    arm_target: ArmJoints,
}

const ARM_FOCUS_TRAVEL_MM: f32 = 5.0;
const ARM_TILT_LIMIT_RAD: f32 = 0.2;
const MAX_INSERTION_MM: f32 = 35.0;
/// The gimbals carry the instrument; the shaft is light. Acceleration-based motors scale with
/// the inertia of their own two links only, so a heavy shaft far out on the chain would make
/// the gimbal servos soft and leave a steady-state error; a light shaft keeps them stiff.
const GIMBAL_INERTIA: f32 = 10.0;
/// Solver iterations per physics step. Two chains of four joints with no contacts converge in
/// two (the servo tests hold the set-points to 0.01 mm either way); rapier's default of four
/// doubles the cost of the simulation for nothing measurable.
const SOLVER_ITERATIONS: usize = 2;
const SHAFT_MASS: f32 = 0.01;

impl SurgicalPhysics {
    /// Builds the scene with the arm at `home_mm` (the camera's lens centre at home) and the
    /// instrument at joint coordinates `rcm` about `trocar_mm`.
    pub(crate) fn new(
        params: PhysicsParams,
        home_mm: Point3,
        trocar_mm: Point3,
        rcm: RcmJoints,
    ) -> Self {
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        world.integration_parameters.dt = params.dt_s as f32;
        world.integration_parameters.num_solver_iterations = SOLVER_ITERATIONS;
        let home = v3(&home_mm.coords);

        // The arm: a fixed base, then x, y, focus (prismatic) and tilt (revolute) links, all at
        // home with identity orientation; the camera is mounted on the last link.
        let base = world.insert_body(RigidBodyBuilder::fixed().translation(home));
        let mut parent = base;
        let (ka, ca) = gains(params.arm_servo_hz, 0.9);
        let travel = params.arm_travel_mm as f32;
        let mut arm_bodies = [base; 4];
        let mut arm_joints = Vec::with_capacity(4);
        for i in 0..4 {
            let body = world.insert_body(link(home, Rotation::IDENTITY, 1.0, 1.0));
            let joint: GenericJoint = match i {
                0..=2 => {
                    let axis = [Vector::X, Vector::Y, Vector::Z][i];
                    let lim = if i == 2 { ARM_FOCUS_TRAVEL_MM } else { travel };
                    PrismaticJointBuilder::new(axis)
                        .limits([-lim, lim])
                        .motor_position(0.0, ka, ca)
                        .build()
                        .into()
                }
                _ => RevoluteJointBuilder::new(Vector::X)
                    .limits([-ARM_TILT_LIMIT_RAD, ARM_TILT_LIMIT_RAD])
                    .motor_position(0.0, ka, ca)
                    .build()
                    .into(),
            };
            arm_joints.push(world.impulse_joints.insert(parent, body, joint, true));
            arm_bodies[i] = body;
            parent = body;
        }

        // The instrument: the trocar (kinematic: it moves only with the eye), a yaw gimbal, a
        // pitch gimbal (both pivoting at the trocar: the remote centre of motion) and the shaft
        // sliding along its axis. The shaft body's origin is the tip.
        let trocar = v3(&trocar_mm.coords);
        let trocar_body =
            world.insert_body(RigidBodyBuilder::kinematic_position_based().translation(trocar));
        let (ki, ci) = gains(params.instrument_servo_hz, 0.9);
        let yaw_rot = quat(&shaft_rotation(rcm.yaw_rad, 0.0));
        let shaft_rot = quat(&shaft_rotation(rcm.yaw_rad, rcm.pitch_rad));
        let yaw_body = world.insert_body(link(trocar, yaw_rot, 1.0, GIMBAL_INERTIA));
        let pitch_body = world.insert_body(link(trocar, shaft_rot, 1.0, GIMBAL_INERTIA));
        let tip = trocar + shaft_rot * Vector::new(0.0, 0.0, -(rcm.depth_mm as f32));
        let shaft_body = world.insert_body(link(tip, shaft_rot, SHAFT_MASS, SHAFT_MASS));
        let j_yaw = world.impulse_joints.insert(
            trocar_body,
            yaw_body,
            RevoluteJointBuilder::new(Vector::Z)
                .motor_position(rcm.yaw_rad as f32, ki, ci)
                .build(),
            true,
        );
        let j_pitch = world.impulse_joints.insert(
            yaw_body,
            pitch_body,
            RevoluteJointBuilder::new(Vector::Y)
                .motor_position(rcm.pitch_rad as f32, ki, ci)
                .build(),
            true,
        );
        let j_depth = world.impulse_joints.insert(
            pitch_body,
            shaft_body,
            PrismaticJointBuilder::new(Vector::new(0.0, 0.0, -1.0))
                .limits([0.0, MAX_INSERTION_MM])
                .motor_position(rcm.depth_mm as f32, ki, ci)
                .build(),
            true,
        );

        SurgicalPhysics {
            world,
            params,
            home_mm,
            arm_bodies,
            arm_joints: [arm_joints[0], arm_joints[1], arm_joints[2], arm_joints[3]],
            trocar_body,
            shaft_body,
            rcm_joints: [j_yaw, j_pitch, j_depth],
            arm_target: ArmJoints {
                x_mm: 0.0,
                y_mm: 0.0,
                focus_mm: 0.0,
                tilt_rad: 0.0,
            },
        }
    }

    /// Sets the arm's joint position targets (clamped to the joint limits).
    pub(crate) fn command_arm(&mut self, target: ArmJoints) {
        let travel = self.params.arm_travel_mm;
        let t = ArmJoints {
            x_mm: target.x_mm.clamp(-travel, travel),
            y_mm: target.y_mm.clamp(-travel, travel),
            focus_mm: target
                .focus_mm
                .clamp(-ARM_FOCUS_TRAVEL_MM as f64, ARM_FOCUS_TRAVEL_MM as f64),
            tilt_rad: target
                .tilt_rad
                .clamp(-ARM_TILT_LIMIT_RAD as f64, ARM_TILT_LIMIT_RAD as f64),
        };
        self.arm_target = t;
        let (k, c) = gains(self.params.arm_servo_hz, 0.9);
        let values = [t.x_mm, t.y_mm, t.focus_mm, t.tilt_rad];
        for (i, h) in self.arm_joints.iter().enumerate() {
            if let Some(j) = self.world.impulse_joints.get_mut(*h, true) {
                let axis = if i == 3 {
                    JointAxis::AngX
                } else {
                    JointAxis::LinX
                };
                j.data.set_motor_position(axis, values[i] as f32, k, c);
            }
        }
    }

    /// Puts the arm at rest at joint values `x_mm`, `y_mm` (clamped to the travel; focus and
    /// tilt at home) and holds it there: a start state, set before the first step, not a
    /// motion. The links are moved where those joint values put them, so no servo has an
    /// error to correct.
    pub(crate) fn place_arm(&mut self, x_mm: f64, y_mm: f64) {
        self.command_arm(ArmJoints {
            x_mm,
            y_mm,
            focus_mm: 0.0,
            tilt_rad: 0.0,
        });
        let t = self.arm_target;
        let home = v3(&self.home_mm.coords);
        let x = Vector::new(t.x_mm as f32, 0.0, 0.0);
        let xy = Vector::new(t.x_mm as f32, t.y_mm as f32, 0.0);
        for (i, h) in self.arm_bodies.iter().enumerate() {
            if let Some(b) = self.world.bodies.get_mut(*h) {
                b.set_translation(home + if i == 0 { x } else { xy }, true);
                b.set_linvel(Vector::ZERO, true);
            }
        }
    }

    /// The arm's current joint targets (after clamping).
    pub(crate) fn arm_target(&self) -> ArmJoints {
        self.arm_target
    }

    /// Sets the instrument holder's joint targets and the trocar's position for the next step.
    pub(crate) fn command_instrument(&mut self, trocar_mm: Point3, rcm: RcmJoints) {
        if let Some(b) = self.world.bodies.get_mut(self.trocar_body) {
            b.set_next_kinematic_translation(v3(&trocar_mm.coords));
        }
        let (k, c) = gains(self.params.instrument_servo_hz, 0.9);
        let targets = [
            (JointAxis::AngX, rcm.yaw_rad),
            (JointAxis::AngX, rcm.pitch_rad),
            (JointAxis::LinX, rcm.depth_mm),
        ];
        for (h, (axis, v)) in self.rcm_joints.iter().zip(targets) {
            if let Some(j) = self.world.impulse_joints.get_mut(*h, true) {
                j.data.set_motor_position(axis, v as f32, k, c);
            }
        }
    }

    /// Advances the simulation by one physics step.
    pub(crate) fn step(&mut self) {
        self.world.step();
    }

    fn pose(&self, h: RigidBodyHandle) -> Iso3 {
        self.world
            .bodies
            .get(h)
            .map(|b| to_iso(b.position()))
            .unwrap_or_else(Iso3::identity)
    }

    /// The last arm link's pose (the camera mount), world frame.
    pub(crate) fn arm_head_pose(&self) -> Iso3 {
        self.pose(self.arm_bodies[3])
    }

    /// The arm's joint values as measured from the simulated links.
    pub(crate) fn arm_joints(&self) -> ArmJoints {
        let p: Vec<Iso3> = self.arm_bodies.iter().map(|h| self.pose(*h)).collect();
        let home = self.home_mm.coords;
        let rel_tilt = p[2].rotation.inverse() * p[3].rotation;
        ArmJoints {
            x_mm: p[0].translation.vector.x - home.x,
            y_mm: p[1].translation.vector.y - p[0].translation.vector.y,
            focus_mm: p[2].translation.vector.z - p[1].translation.vector.z,
            tilt_rad: rel_tilt.scaled_axis().x,
        }
    }

    /// The instrument tip and the unit shaft axis (tip towards trocar), world frame.
    pub(crate) fn tip_and_axis(&self) -> (Point3, Vec3) {
        let s = self.pose(self.shaft_body);
        (Point3::from(s.translation.vector), s.rotation * Vec3::z())
    }

    /// The trocar's current position, world frame.
    pub(crate) fn trocar(&self) -> Point3 {
        Point3::from(self.pose(self.trocar_body).translation.vector)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::kinematics::{rcm_joints, rcm_tip, sphere_point};

    fn params() -> PhysicsParams {
        PhysicsParams {
            dt_s: 0.0125,
            arm_servo_hz: 6.0,
            arm_travel_mm: 8.0,
            instrument_servo_hz: 15.0,
        }
    }

    #[test]
    fn arm_reaches_a_commanded_move_through_its_servos() {
        let trocar = sphere_point(&Point3::origin(), 12.0, 50f64.to_radians(), 3.1);
        let tip = Point3::new(0.0, 0.0, -9.0);
        let home = Point3::new(0.0, 0.0, 29.0);
        let mut ph = SurgicalPhysics::new(params(), home, trocar, rcm_joints(&trocar, &tip));
        ph.command_arm(ArmJoints {
            x_mm: 1.0,
            y_mm: -0.5,
            focus_mm: 0.0,
            tilt_rad: 0.0,
        });
        ph.step();
        let early = ph.arm_joints();
        assert!(early.x_mm < 0.5, "a servo cannot jump: {early:?}");
        for _ in 0..160 {
            ph.step();
        }
        let j = ph.arm_joints();
        assert!(
            (j.x_mm - 1.0).abs() < 0.01 && (j.y_mm + 0.5).abs() < 0.01,
            "{j:?}"
        );
        assert!(j.focus_mm.abs() < 0.01 && j.tilt_rad.abs() < 0.01, "{j:?}");
        let head = ph.arm_head_pose().translation.vector;
        assert!((head.x - 1.0).abs() < 0.01 && (head.y + 0.5).abs() < 0.01);
        // Joint limits hold.
        ph.command_arm(ArmJoints {
            x_mm: 50.0,
            y_mm: 0.0,
            focus_mm: 0.0,
            tilt_rad: 0.0,
        });
        assert_eq!(ph.arm_target().x_mm, 8.0);
    }

    #[test]
    fn a_placed_arm_starts_and_stays_at_its_joint_values() {
        let trocar = sphere_point(&Point3::origin(), 12.0, 50f64.to_radians(), 3.1);
        let tip = Point3::new(0.0, 0.0, -9.0);
        let home = Point3::new(0.0, 0.0, 29.0);
        let mut ph = SurgicalPhysics::new(params(), home, trocar, rcm_joints(&trocar, &tip));
        ph.place_arm(-3.0, 2.5);
        let j = ph.arm_joints();
        assert!(
            (j.x_mm + 3.0).abs() < 1e-5 && (j.y_mm - 2.5).abs() < 1e-5,
            "{j:?}"
        );
        for _ in 0..80 {
            ph.step();
        }
        let j = ph.arm_joints();
        assert!(
            (j.x_mm + 3.0).abs() < 1e-3 && (j.y_mm - 2.5).abs() < 1e-3,
            "{j:?}"
        );
        assert!(j.focus_mm.abs() < 1e-3 && j.tilt_rad.abs() < 1e-3, "{j:?}");
        let head = ph.arm_head_pose().translation.vector;
        assert!((head.x + 3.0).abs() < 1e-3 && (head.y - 2.5).abs() < 1e-3);
        assert_eq!(ph.arm_target().x_mm, -3.0);
        // Past the travel, the arm is placed at its limit.
        ph.place_arm(20.0, 0.0);
        assert!((ph.arm_joints().x_mm - 8.0).abs() < 1e-5);
    }

    #[test]
    fn instrument_tracks_its_setpoint_about_the_trocar() {
        let trocar = sphere_point(&Point3::origin(), 12.0, 50f64.to_radians(), 3.1);
        let tip0 = Point3::new(0.0, 0.0, -9.0);
        let mut ph = SurgicalPhysics::new(
            params(),
            Point3::new(0.0, 0.0, 29.0),
            trocar,
            rcm_joints(&trocar, &tip0),
        );
        let (t, axis) = ph.tip_and_axis();
        assert!((t - tip0).norm() < 1e-3, "starts where placed: {t}");
        assert!(((trocar - t).normalize() - axis).norm() < 1e-3);
        let target = Point3::new(1.0, -0.8, -8.5);
        let j = rcm_joints(&trocar, &target);
        for _ in 0..80 {
            ph.command_instrument(trocar, j);
            ph.step();
        }
        let (t, axis) = ph.tip_and_axis();
        assert!((t - target).norm() < 0.02, "tip {t} vs {target}");
        // The shaft still passes through the trocar (remote centre of motion).
        let back = rcm_tip(&trocar, &RcmJoints { depth_mm: 0.0, ..j });
        let along = t + axis * (trocar - t).norm();
        assert!(
            (along - back).norm() < 0.02,
            "shaft misses the trocar by {}",
            (along - back).norm()
        );
    }
}
