<edges>
    <edge id="road" from="o0" to="o1" numLanes="3" speed="27.78"/>
</edges>
