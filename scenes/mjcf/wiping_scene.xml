<!--
  The wiping scene: the torque-controlled Panda (panda.xml, base at the origin on a table top
  at z = 0) and the unknown rigid surface, a height field on the table.

  Height field: nrow, ncol and size must equal vaufic_jax.scenes.grid (NROW, NCOL,
  SIZE_X_M / 2, SIZE_Y_M / 2, ELEVATION_M, BASE_M); vaufic_jax.robot.load_model checks this and
  writes the heights (all zero here). MuJoCo's convention: data[r * ncol + c] is the height, as
  a fraction of ELEVATION_M, at x = -SIZE_X/2 + SIZE_X c / (ncol - 1),
  y = -SIZE_Y/2 + SIZE_Y r / (nrow - 1) in the surface frame, whose origin is the geom
  "surface" at grid.P_0_SURFACE.

  Simulation options:
  - timestep 1 ms: the Panda's 1 kHz torque interface (paper Sec. V, tactile loop at 1000 Hz).
  - integrator Euler (semi-implicit: qvel first, then qpos with the new qvel). With no joint
    damping there is no implicit damping term, so a step is exactly
    M (qvel' - qvel) = dt (tau - qfrc_bias + qfrc_passive + qfrc_constraint), the discrete
    model of the momentum observer in vaufic_jax.sensing. implicitfast would add nothing
    without damping and would only cost MJX time.
  - solver Newton, 4 iterations, 8 line-search iterations, pyramidal friction cone, dense
    Jacobian: Newton converges in 1-3 iterations on these few contact rows, the pyramidal cone
    keeps every constraint row scalar (cheap in MJX), and the loop stays short. Gradients
    through mjx.step need iterations = 1 (load_model(solver_iterations=1)).
  - Only the tool-pad spheres and the surface collide, through the explicit pairs below
    (every other geom has contype = conaffinity = 0).
  Contact: friction 0.5 (sliding), like the paper's high-friction 3D-printed part whose
  lateral forces reach 10 N at 15 N normal (paper Sec. V-C), condim 3 (no torsional or rolling
  friction: the pad is flat and the moment comes from the sphere ring).
  solref 0.03 1, solimp 0.3 0.9 0.004 0.5 2: a compliant, critically damped pad (a wiping
  tool's sponge or cloth: impedance from 0.3 at first touch to 0.9 at 4 mm). Why: MuJoCo's
  sphere-hfield collider (C and MJX alike) gives each pad sphere 2-3 coincident contacts from
  the prisms of neighbouring grid triangles, some with normals tilted off the surface, and
  their set changes as the pad slides. With a stiff contact these switches kick the sliding
  pad into a bounce. Measured on the paper's surface, oracle vision, 1 kHz samples while
  wiping (t = 6-10 s): solref 0.003 1: out of contact 83 %, true normal-force peaks 403 N;
  0.01 1: 58 %, 127 N; 0.02 3 (impedance 0.5-0.95): 17 %, 37 N; this pad: 1.5 %, peaks 24 N,
  std 2.5 N for a 15 N command (the stiff two from a start 7 cm earlier on the path). Elliptic cones, 10 solver iterations or a faster observer
  did not remove the chatter: the elliptic cone lowers it by 40 % on the height field and
  removes it on a plane, where the pyramidal cone alone still chatters (docs/contact.md,
  "What makes it chatter").
-->
<mujoco model="vaufic_wiping_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" solver="Newton" iterations="4" ls_iterations="8"
          cone="pyramidal" jacobian="dense" gravity="0 0 -9.81"/>
  <size memory="4M"/>

  <visual>
    <global offwidth="1280" offheight="720" azimuth="150" elevation="-25"/>
    <quality shadowsize="4096"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <include file="panda.xml"/>

  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.32 0.34 0.37" rgb2="0.26 0.28 0.31"
             width="512" height="512"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="6 6" reflectance="0.05"/>
    <material name="table_mat" rgba="0.62 0.52 0.42 1"/>
    <material name="surface_mat" rgba="0.35 0.6 0.85 1" specular="0.4" shininess="0.5"/>
    <hfield name="surface" nrow="64" ncol="33" size="0.13 0.255 0.06 0.01"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0.5 -0.5 3" dir="-0.2 0.2 -1" diffuse="0.7 0.7 0.7"
           castshadow="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 -0.75" material="floor_mat"
          contype="0" conaffinity="0"/>
    <geom name="table" type="box" size="0.55 0.6 0.02" pos="0.3 0 -0.02" material="table_mat"
          contype="0" conaffinity="0"/>
    <geom name="surface" type="hfield" hfield="surface" pos="0.55 0 0" material="surface_mat"
          contype="0" conaffinity="0" condim="3" friction="0.5 0.005 0.0001"/>
    <!-- The "mujoco_analytic" contact's tangent planes, one per pad sphere (vaufic_jax/contact/
         mujoco_analytic.py): that model points the pad pairs at them and moves each, every
         step, to the analytic surface's tangent plane at its sphere's closest point. Inert
         otherwise: no pair names them, contype = conaffinity = 0, group 5 and alpha 0 (not
         rendered, not seen by mj_ray). -->
    <geom name="pad_0_plane" type="plane" size="0 0 1" rgba="0 0 0 0" group="5" contype="0"
          conaffinity="0"/>
    <geom name="pad_1_plane" type="plane" size="0 0 1" rgba="0 0 0 0" group="5" contype="0"
          conaffinity="0"/>
    <geom name="pad_2_plane" type="plane" size="0 0 1" rgba="0 0 0 0" group="5" contype="0"
          conaffinity="0"/>
    <!-- Third-person view of the robot and the surface (for videos). -->
    <camera name="overview" pos="1.35 -1.05 0.85" xyaxes="0.7593 0.6508 0  -0.2768 0.323 0.905"
            fovy="45"/>
  </worldbody>

  <contact>
    <pair name="pad_0_surface" geom1="surface" geom2="pad_0" condim="3"
          friction="0.5 0.5 0.005 0.0001 0.0001" solref="0.03 1" solimp="0.3 0.9 0.004 0.5 2"/>
    <pair name="pad_1_surface" geom1="surface" geom2="pad_1" condim="3"
          friction="0.5 0.5 0.005 0.0001 0.0001" solref="0.03 1" solimp="0.3 0.9 0.004 0.5 2"/>
    <pair name="pad_2_surface" geom1="surface" geom2="pad_2" condim="3"
          friction="0.5 0.5 0.005 0.0001 0.0001" solref="0.03 1" solimp="0.3 0.9 0.004 0.5 2"/>
  </contact>
</mujoco>
