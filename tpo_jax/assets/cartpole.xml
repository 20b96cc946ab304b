<!-- Cart-pole for the swing-up task (tpo_jax.envs, "cartpole_swingup"): DeepMind Control
     Suite's cart-pole model (a 1 kg cart on a +-1.8 m rail, a 1 m, 0.1 kg pole, a +-10 N
     motor), without the visual-only geoms. Contact is off (nothing collides); the rail's ends
     are the slider's joint limit, the one constraint, so the solver needs 1 / 4 iterations as
     in MuJoCo Playground's port. -->
<mujoco model="cartpole">
  <option timestep="0.01" iterations="1" ls_iterations="4">
    <flag contact="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" limited="true" axis="1 0 0" range="-1.8 1.8"
             solreflimit="0.08 1" damping="5e-4"/>
      <geom name="cart" type="box" size="0.2 0.15 0.1" mass="1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="2e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.045" mass="0.1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="slide" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
