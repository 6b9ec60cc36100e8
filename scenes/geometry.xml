<!-- Geometry only, for ray casting (mitsuface.render.raycast): the head PLY $mesh_file. -->
<scene version="3.0.0">
    <shape type="ply" id="head">
        <string name="filename" value="$mesh_file"/>
    </shape>
</scene>
