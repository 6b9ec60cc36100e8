<!-- Head lit by an HDR environment map EXR ($envmap_file, Mitsuba lat-long, linear), scaled by $envmap_scale.
     Built only by mitsuface/scene.py: mi.load_file(path, mesh_file=..., albedo_file=..., ...).
     Head: PLY with per-vertex UVs in Mitsuba's top-left convention (v' = 1 - v), albedo EXR linear.
     Sensor: OpenCV camera converted by mitsuface.camera (to_world, fov_x, principal point offset). -->
<scene version="3.0.0">
    <default name="spp" value="64"/>
    <default name="max_depth" value="3"/>
    <default name="width" value="256"/>
    <default name="height" value="256"/>
    <default name="fov" value="30"/>
    <default name="ppo_x" value="0"/>
    <default name="ppo_y" value="0"/>
    <default name="to_world" value="-1 0 0 0 0 1 0 0 0 0 -1 0.6 0 0 0 1"/>
    <default name="sample_border" value="true"/>
    <default name="envmap_scale" value="1"/>

    <integrator type="path">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective" id="sensor">
        <string name="fov_axis" value="x"/>
        <float name="fov" value="$fov"/>
        <float name="principal_point_offset_x" value="$ppo_x"/>
        <float name="principal_point_offset_y" value="$ppo_y"/>
        <float name="near_clip" value="0.01"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <matrix value="$to_world"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm" id="film">
            <integer name="width" value="$width"/>
            <integer name="height" value="$height"/>
            <string name="pixel_format" value="rgb"/>
            <boolean name="sample_border" value="$sample_border"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="ply" id="head">
        <string name="filename" value="$mesh_file"/>
        <bsdf type="diffuse" id="skin">
            <texture type="bitmap" name="reflectance" id="albedo">
                <string name="filename" value="$albedo_file"/>
                <boolean name="raw" value="true"/>
                <string name="wrap_mode" value="clamp"/>
            </texture>
        </bsdf>
    </shape>

    <emitter type="envmap" id="envmap">
        <string name="filename" value="$envmap_file"/>
        <float name="scale" value="$envmap_scale"/>
    </emitter>
</scene>
