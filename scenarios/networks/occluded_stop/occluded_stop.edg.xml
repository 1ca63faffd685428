<edges>
    <edge id="road" from="o0" to="o1" numLanes="3" speed="22.22"/>
</edges>
