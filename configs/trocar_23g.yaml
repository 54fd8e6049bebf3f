# 23G valved trocar cannula and the eye it sits in. Millimetres.
# The Trocar Entry Point (TEP) is the centre of the entry opening on top of the hub; the
# trocar +Z axis points out of the eye (CONVENTIONS.md).
trocar:
  name: 23G valved trocar
  gauge: 23
  hub_diameter_mm: 2.0            # cylindrical hub above the collar
  hub_height_mm: 1.1
  collar_diameter_mm: 2.6         # flat collar resting on the sclera
  collar_height_mm: 0.25
  cannula_outer_diameter_mm: 0.75 # tube inside the eye (a 23G instrument, 0.64 mm, passes)
  cannula_inner_diameter_mm: 0.65
  cannula_length_mm: 3.6
  lumen_diameter_mm: 0.65         # the dark entry opening at the TEP; docking must hit it
eye:
  globe_diameter_mm: 24.0         # adult human globe
  limbus_radius_mm: 5.75          # corneal diameter ~11.5 mm
  cornea_radius_of_curvature_mm: 7.8
  iris_radius_mm: 5.6
  pupil_radius_mm: 1.8
  trocar_posterior_to_limbus_mm: 3.5   # arc length on the sclera, as in the paper
