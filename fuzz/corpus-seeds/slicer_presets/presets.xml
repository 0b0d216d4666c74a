<?xml version="1.0" encoding="UTF-8"?>
<VolumeProperties>
  <VolumeProperty name="CT-AAA" interpolation="1" shade="1" ambient="0.1" diffuse="0.9" specular="0.2"
    specularPower="10" scalarOpacity="12 -3024 0 143.556 0 166.222 0.686275 214.389 0.696078 419.736 0.833333 3071 0.803922"
    gradientOpacity="4 0 1 255 1"
    colorTransfer="8 -3024 0 0 0 3071 1 1 1" effectiveRange="143.556 419.736"/>
  <VolumeProperty name="MR-Default" shade="0" scalarOpacity="4 0 0 20 1" colorTransfer="4 0 0.5 0.5 0.5"/>
</VolumeProperties>
