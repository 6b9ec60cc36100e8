<!-- Geometry refinement by inverse rendering with a surrogate texture (§4.3–4.4).
     The head *emits* its surrogate texture T ($texture_file, linear EXR): an `area` emitter whose
     radiance is the bitmap, a black diffuse BSDF and no other emitter, so the rendered pixel is
     T(uv) with no lighting dependence (ambient L^a baked into T). Chosen by measurement over a
     Python surrogate BSDF, see docs/gradients.md ("Surrogate-texture scene").
     Built only by mitsuface/scene.py (build_refine_scene): mi.load_file(path, mesh_file=..., ...).
     Head: PLY with per-vertex UVs in Mitsuba's top-left convention (v' = 1 - v).
     Integrator prb_projective, max_depth 1 (camera ray → emitter), sppi=0, film sample_border=true.
     Parameter keys: head.vertex_positions, head.emitter.radiance.data. -->
<scene version="3.0.0">
    <default name="spp" value="8"/>
    <default name="width" value="256"/>
    <default name="height" value="256"/>
    <default name="fov" value="30"/>
    <default name="ppo_x" value="0"/>
    <default name="ppo_y" value="0"/>
    <default name="to_world" value="-1 0 0 0 0 1 0 0 0 0 -1 0.6 0 0 0 1"/>
    <integrator type="prb_projective">
        <integer name="max_depth" value="1"/>
        <integer name="sppi" value="0"/>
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
            <boolean name="sample_border" value="true"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="ply" id="head">
        <string name="filename" value="$mesh_file"/>
        <bsdf type="diffuse" id="black">
            <rgb name="reflectance" value="0"/>
        </bsdf>
        <emitter type="area" id="surrogate">
            <texture type="bitmap" name="radiance" id="texture">
                <string name="filename" value="$texture_file"/>
                <boolean name="raw" value="true"/>
                <string name="wrap_mode" value="clamp"/>
            </texture>
        </emitter>
    </shape>
</scene>
