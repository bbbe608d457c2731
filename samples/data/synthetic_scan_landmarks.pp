<!DOCTYPE PickedPoints>
<PickedPoints>
 <DocumentData>
  <DataFileName name=""/>
  <templateName name=""/>
 </DocumentData>
 <point x="-32.29" y="30.681" z="26.123" active="1" name="right_eye_outer"/>
 <point x="-8.296" y="28.902" z="34.383" active="1" name="right_eye_inner"/>
 <point x="22.414" y="28.902" z="28.968" active="1" name="left_eye_inner"/>
 <point x="42.135" y="30.681" z="12.999" active="1" name="left_eye_outer"/>
 <point x="12.663" y="-0.49" z="63.457" active="1" name="nose_tip"/>
 <point x="-17.115" y="-40.181" z="41.422" active="1" name="mouth_right"/>
 <point x="33.108" y="-40.181" z="32.566" active="1" name="mouth_left"/>
 <point x="8.214" y="-87.986" z="38.229" active="1" name="chin"/>
</PickedPoints>
