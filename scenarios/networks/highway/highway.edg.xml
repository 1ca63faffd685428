<edges>
    <edge id="hw" from="h0" to="h1" numLanes="4" speed="33.33"/>
</edges>
