<!--
  Franka Emika Panda with the Franka Hand: the one robot model of the project.

  Read by MuJoCo (services/sim attaches it into its world with mujoco.MjSpec) and by pinocchio
  (common/robot/kinematics.py, pinocchio.buildModelFromMJCF). Written by hand from Franka's
  modified-DH table (Craig's convention, see shared/REFERENCES.md):

      T(i-1 -> i) = RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i)

  so body link<i> sits in link<i-1> at pos = (a_i, -sin(alpha_i) d_i, cos(alpha_i) d_i) with
  quat = RotX(alpha_i) = (cos(alpha_i/2), sin(alpha_i/2), 0, 0), and joint<i> turns about the
  body's own z axis through its origin. Body frames therefore are Franka's DH frames.

      i      1      2       3       4        5       6      7     flange
      a      0      0       0       0.0825  -0.0825  0      0.088  0
      d      0.333  0       0.316   0        0.384   0      0      0.107
      alpha  0     -pi/2    pi/2    pi/2    -pi/2    pi/2   pi/2   0

  Names (MuJoCo prefixes them when the file is attached into a scene):
    bodies     link0 .. link7, hand, left_finger, right_finger
    joints     joint1 .. joint7 (arm, hinge), finger_joint1, finger_joint2 (slide, 0..0.04 m each)
    sites      flange (link7, 0.107 m along z), tcp (hand, 0.1034 m along z = between the pads)
    geoms      left_pad, right_pad: the finger pads (HandoverSim's pad region), the only finger
               collision geometry; every other collision geom is a capsule or a box in class
               "collision"
    actuators  actuator1 .. actuator7 (joint position servos, force limited by the torque limits),
               gripper (width of the opening in metres, 0..0.08, drives the finger tendon)
    keyframe   home = [0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4], fingers open

  Hand geometry (palm box, finger boxes) mirrors the constants in common/robot/gripper.py; the
  tests check that the two agree.

  Contacts: MuJoCo's parent/child filter drops contacts between neighbouring bodies; the
  <exclude> list below also drops the pairs two or three joints apart whose housings touch by
  construction (for instance link5 with link7 around the wrist), so a physically sensible
  self-collision remains between the hand and the lower arm and base. Robot collision geoms use
  contype = conaffinity = 1 (MuJoCo's default) so they meet ordinary scene geoms.
  Bodies have gravcomp="1": the real Franka compensates gravity inside its controller, so the
  position servos only have to track.
-->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="panda">
      <joint armature="0.1" damping="1"/>
      <default class="visual">
        <geom type="capsule" contype="0" conaffinity="0" group="2" density="0" rgba="0.95 0.95 0.95 1"/>
        <default class="visual_dark">
          <geom rgba="0.25 0.25 0.27 1"/>
        </default>
      </default>
      <default class="collision">
        <geom type="capsule" contype="1" conaffinity="1" group="3" density="0" rgba="0.2 0.6 0.9 0.4"/>
        <default class="pad">
          <!-- Grippy pads: torsional and rolling friction so a pinched object does not spin.
               Priority 1, as the sim's objects have (services/sim/objects.py, STIFF_CONTACT): a
               geom of higher priority sets the whole contact, and at priority 0 the objects' own
               condim 3 and friction 1 ruled every pinch (no torsional friction: pinched bottles
               turned and slid out of the pads). At equal priority MuJoCo takes the larger condim
               and friction and averages solref / solimp: the pads' are STIFF_CONTACT's, so a pinch
               keeps a hard object's stiffness (a card must not be squeezed through). -->
          <geom type="box" condim="6" friction="1.5 0.02 0.0002" solref="0.002 1" solimp="0.99 0.999 0.0005"
                priority="1"/>
        </default>
      </default>
      <!-- Position servos: force = kp (ctrl - q) - kv qdot, clipped to the torque limit. kv is kept
           small because it brakes every motion, not only the error: with kv = 40 a joint at its
           2.175 rad/s velocity limit already spends 87 Nm on it. These gains track a quintic
           move at the velocity limits within 0.02 rad, with the Euler or implicitfast integrator
           at 1 or 2 ms steps (tests/robot/test_panda_model.py). -->
      <default class="big_joint">
        <position kp="4500" kv="40" forcerange="-87 87"/>
      </default>
      <default class="small_joint">
        <position kp="2000" kv="5" forcerange="-12 12"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="10"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="panda">
      <inertial pos="-0.041018 -0.00014 0.049974" mass="0.629769" diaginertia="0.00315 0.00388 0.004285"/>
      <geom name="link0_c0" class="collision" fromto="0 0 0.07 0 0 0.13" size="0.07"/>
      <geom name="link0_c1" class="collision" fromto="-0.11 0 0.06 -0.03 0 0.06" size="0.06"/>
      <geom class="visual" fromto="0 0 0.07 0 0 0.13" size="0.07"/>
      <geom class="visual_dark" fromto="-0.11 0 0.06 -0.03 0 0.06" size="0.06"/>

      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" diaginertia="0.70337 0.70661 0.009117"/>
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom name="link1_c0" class="collision" fromto="0 0 -0.19 0 0 -0.06" size="0.065"/>
        <geom class="visual" fromto="0 0 -0.19 0 0 -0.06" size="0.065"/>

        <body name="link2" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" diaginertia="0.007962 0.02811 0.025995"/>
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom name="link2_c0" class="collision" fromto="0 0 -0.07 0 0 0.07" size="0.065"/>
          <geom name="link2_c1" class="collision" fromto="0 0 0 0 -0.13 0" size="0.06"/>
          <geom class="visual_dark" fromto="0 0 -0.07 0 0 0.07" size="0.065"/>
          <geom class="visual" fromto="0 0 0 0 -0.13 0" size="0.06"/>

          <body name="link3" pos="0 -0.316 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" diaginertia="0.037242 0.036155 0.01083"/>
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom name="link3_c0" class="collision" fromto="0 0 -0.20 0 0 -0.05" size="0.06"/>
            <geom name="link3_c1" class="collision" fromto="0 0 -0.05 0.0825 0 0" size="0.055"/>
            <geom class="visual" fromto="0 0 -0.20 0 0 -0.05" size="0.06"/>
            <geom class="visual" fromto="0 0 -0.05 0.0825 0 0" size="0.055"/>

            <body name="link4" pos="0.0825 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" diaginertia="0.025853 0.019552 0.028323"/>
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom name="link4_c0" class="collision" fromto="0 0 -0.07 0 0 0.07" size="0.065"/>
              <geom name="link4_c1" class="collision" fromto="0 0 0 -0.0825 0.12 0" size="0.055"/>
              <geom class="visual_dark" fromto="0 0 -0.07 0 0 0.07" size="0.065"/>
              <geom class="visual" fromto="0 0 0 -0.0825 0.12 0" size="0.055"/>

              <body name="link5" pos="-0.0825 0.384 0" quat="0.7071067811865476 -0.7071067811865476 0 0" gravcomp="1">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" diaginertia="0.035549 0.029474 0.008627"/>
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom name="link5_c0" class="collision" fromto="0 0 -0.28 0 0 -0.15" size="0.06"/>
                <geom name="link5_c1" class="collision" fromto="0 0.08 -0.21 0 0.08 -0.07" size="0.03"/>
                <geom class="visual" fromto="0 0 -0.28 0 0 -0.15" size="0.06"/>
                <geom class="visual" fromto="0 0.08 -0.21 0 0.08 -0.07" size="0.03"/>

                <body name="link6" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" diaginertia="0.001964 0.004354 0.005433"/>
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom name="link6_c0" class="collision" fromto="0 0 -0.07 0 0 0.01" size="0.055"/>
                  <geom name="link6_c1" class="collision" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <geom class="visual_dark" fromto="0 0 -0.07 0 0 0.01" size="0.055"/>
                  <geom class="visual" fromto="0 0 0 0.088 0 0" size="0.045"/>

                  <body name="link7" pos="0.088 0 0" quat="0.7071067811865476 0.7071067811865476 0 0" gravcomp="1">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" diaginertia="0.012516 0.010027 0.004815"/>
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom name="link7_c0" class="collision" fromto="0 0 -0.03 0 0 0.07" size="0.045"/>
                    <geom class="visual_dark" fromto="0 0 -0.03 0 0 0.07" size="0.045"/>
                    <site name="flange" pos="0 0 0.107" size="0.005" rgba="1 0 0 1" group="4"/>

                    <!-- Franka Hand: on the flange, turned -45 degrees about z. -->
                    <body name="hand" pos="0 0 0.107" quat="0.9238795325112867 0 0 -0.3826834323650898" gravcomp="1">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="palm" class="collision" type="box" pos="0 0 0.0292" size="0.03 0.1 0.0292"/>
                      <geom class="visual" type="box" pos="0 0 0.0292" size="0.03 0.1 0.0292"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.005" rgba="0 1 0 1" group="4"/>

                      <!-- Finger frames at 0.0584 m on the hand's z; each finger slides
                           outward along its own +y, the right one is the left turned 180 deg. -->
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.009 0.027" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="left_pad" class="pad" pos="0 0.009 0.027" size="0.011 0.009 0.027"/>
                        <geom class="visual_dark" type="box" pos="0 0.009 0.027" size="0.011 0.009 0.027"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial pos="0 0.009 0.027" mass="0.015" diaginertia="2.375e-06 2.375e-06 7.5e-07"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="right_pad" class="pad" pos="0 0.009 0.027" size="0.011 0.009 0.027"/>
                        <geom class="visual_dark" type="box" pos="0 0.009 0.027" size="0.011 0.009 0.027"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="link0" body2="link1"/>
    <exclude body1="link0" body2="link2"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link2" body2="link4"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link5" body2="link7"/>
    <exclude body1="link6" body2="hand"/>
    <exclude body1="link5" body2="hand"/>
    <exclude body1="link6" body2="left_finger"/>
    <exclude body1="link6" body2="right_finger"/>
    <exclude body1="link7" body2="left_finger"/>
    <exclude body1="link7" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <tendon>
    <!-- Length = q1 + q2 = the opening between the pads, so the gripper actuator commands width. -->
    <fixed name="finger_split">
      <joint joint="finger_joint1" coef="1"/>
      <joint joint="finger_joint2" coef="1"/>
    </fixed>
  </tendon>

  <equality>
    <!-- The Franka Hand's fingers are geared together: they always move symmetrically. -->
    <joint joint1="finger_joint1" joint2="finger_joint2" solref="0.005 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <actuator>
    <position name="actuator1" joint="joint1" class="big_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="actuator2" joint="joint2" class="big_joint" ctrlrange="-1.7628 1.7628"/>
    <position name="actuator3" joint="joint3" class="big_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="actuator4" joint="joint4" class="big_joint" ctrlrange="-3.0718 -0.0698"/>
    <position name="actuator5" joint="joint5" class="small_joint" ctrlrange="-2.8973 2.8973"/>
    <position name="actuator6" joint="joint6" class="small_joint" ctrlrange="-0.0175 3.7525"/>
    <position name="actuator7" joint="joint7" class="small_joint" ctrlrange="-2.8973 2.8973"/>
    <!-- Franka Hand: 70 N continuous grasp force; 1000 N/m, so closing on a 5 cm object from a
         command of 0 squeezes with 50 N. Damping comes from the finger joints (integrated
         implicitly even by the Euler integrator, unlike an actuator kv on these light fingers). -->
    <position name="gripper" tendon="finger_split" kp="1000" ctrlrange="0 0.08" forcerange="-70 70"/>
  </actuator>

  <keyframe>
    <key name="home"
         qpos="0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.04 0.04"
         ctrl="0 -0.7853981633974483 0 -2.356194490192345 0 1.5707963267948966 0.7853981633974483 0.08"/>
  </keyframe>
</mujoco>
