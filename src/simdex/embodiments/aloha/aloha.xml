<!-- ALOHA: the two ViperX vx300s arms of gym-aloha (bimanual_viperx_transfer_cube.xml without the
     scene, the box and the actuators). vx300s_*.xml and the meshes are unchanged copies. -->
<mujoco model="aloha">
    <include file="vx300s_dependencies.xml"/>
    <worldbody>
        <include file="vx300s_left.xml"/>
        <include file="vx300s_right.xml"/>
    </worldbody>
</mujoco>
