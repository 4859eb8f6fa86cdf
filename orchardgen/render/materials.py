"""Cycles materials: four procedural barks (``bark_brown``, ``bark_brown_02``, ``willow_bark``,
``willow_bark_02``), a user's image textures (colour + normal map, box-projected object coordinates),
and the scene's ground, post, wire and box materials."""

from __future__ import annotations

import bpy

from orchardgen.render.compat import new_material

# name: (dark colour, light colour, noise scale, crack strength (voronoi), bump strength, roughness)
BARKS = {
    "bark_brown": ((0.045, 0.028, 0.018), (0.16, 0.11, 0.075), 60.0, 0.0, 0.35, 0.85),
    "bark_brown_02": ((0.06, 0.05, 0.04), (0.22, 0.18, 0.14), 45.0, 0.6, 0.5, 0.9),
    "willow_bark": ((0.07, 0.065, 0.035), (0.25, 0.24, 0.15), 35.0, 0.3, 0.3, 0.8),
    "willow_bark_02": ((0.09, 0.035, 0.02), (0.3, 0.14, 0.08), 80.0, 0.2, 0.4, 0.75),
}


#: The seed's noise for its box material (Noise Texture inputs).
NOISY_METAL_NOISE = {"Scale": 120.0, "Detail": 8.0, "Roughness": 0.55, "Distortion": 0.1}


def _principled(mat):
    nodes = mat.node_tree.nodes
    return nodes.get("Principled BSDF") or nodes.new("ShaderNodeBsdfPrincipled")


def _ramp(nodes, links, fac_socket, c0, c1):
    ramp = nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.elements[0].color = (*c0, 1.0)
    ramp.color_ramp.elements[1].color = (*c1, 1.0)
    links.new(fac_socket, ramp.inputs["Fac"])
    return ramp


def procedural_bark(name: str):
    dark, light, scale, cracks, bump_strength, rough = BARKS[name]
    mat = new_material(name)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = _principled(mat)
    coords = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = scale
    noise.inputs["Detail"].default_value = 8.0
    links.new(coords.outputs["Object"], noise.inputs["Vector"])
    fac = noise.outputs["Fac"]
    if cracks > 0:
        vor = nodes.new("ShaderNodeTexVoronoi")
        vor.feature = "DISTANCE_TO_EDGE"
        vor.inputs["Scale"].default_value = scale * 0.4
        links.new(coords.outputs["Object"], vor.inputs["Vector"])
        mix = nodes.new("ShaderNodeMath")
        mix.operation = "MULTIPLY_ADD"
        mix.inputs[1].default_value = cracks
        links.new(vor.outputs["Distance"], mix.inputs[0])
        links.new(noise.outputs["Fac"], mix.inputs[2])
        fac = mix.outputs["Value"]
    ramp = _ramp(nodes, links, fac, dark, light)
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bump = nodes.new("ShaderNodeBump")
    bump.inputs["Strength"].default_value = bump_strength
    bump.inputs["Distance"].default_value = 0.002
    links.new(fac, bump.inputs["Height"])
    links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
    bsdf.inputs["Roughness"].default_value = rough
    return mat


def image_bark(name: str, colour_path: str, normal_path: str, scale: float):
    """A user's bark images, box-projected on object coordinates (scaled: ``scale`` repeats per metre; the
    seed's mapping scale is 0.35: one image over 2.9 m)."""
    mat = new_material(name)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = _principled(mat)
    coords = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Scale"].default_value = (scale, scale, scale)
    links.new(coords.outputs["Object"], mapping.inputs["Vector"])
    col = nodes.new("ShaderNodeTexImage")
    col.image = bpy.data.images.load(colour_path, check_existing=True)
    col.projection = "BOX"
    col.projection_blend = 0.2
    links.new(mapping.outputs["Vector"], col.inputs["Vector"])
    links.new(col.outputs["Color"], bsdf.inputs["Base Color"])
    nrm = nodes.new("ShaderNodeTexImage")
    nrm.image = bpy.data.images.load(normal_path, check_existing=True)
    nrm.image.colorspace_settings.name = "Non-Color"
    nrm.projection = "BOX"
    nrm.projection_blend = 0.2
    links.new(mapping.outputs["Vector"], nrm.inputs["Vector"])
    nmap = nodes.new("ShaderNodeNormalMap")
    links.new(nrm.outputs["Color"], nmap.inputs["Color"])
    links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
    bsdf.inputs["Roughness"].default_value = 0.85
    return mat


def ground():
    mat = new_material("ground")
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = _principled(mat)
    coords = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    noise.inputs["Scale"].default_value = 3.0
    noise.inputs["Detail"].default_value = 6.0
    links.new(coords.outputs["Object"], noise.inputs["Vector"])
    ramp = _ramp(nodes, links, noise.outputs["Fac"], (0.08, 0.06, 0.04), (0.12, 0.16, 0.06))
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Roughness"].default_value = 0.95
    return mat


def plain(name: str, colour, metallic: float = 0.0, roughness: float = 0.6):
    mat = new_material(name)
    bsdf = _principled(mat)
    bsdf.inputs["Base Color"].default_value = (*colour, 1.0)
    bsdf.inputs["Metallic"].default_value = metallic
    bsdf.inputs["Roughness"].default_value = roughness
    return mat


def noisy_metal(name: str = "box_noisy_metal"):
    """The seed's box material: noise (object coordinates; scale 120, detail 8, roughness 0.55, distortion
    0.1) into a colour ramp from (0.45, 0.47, 0.50) to (0.80, 0.82, 0.85), metallic 1, roughness 0.25."""
    mat = new_material(name)
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    bsdf = _principled(mat)
    coords = nodes.new("ShaderNodeTexCoord")
    noise = nodes.new("ShaderNodeTexNoise")
    for key, value in NOISY_METAL_NOISE.items():
        noise.inputs[key].default_value = value
    links.new(coords.outputs["Object"], noise.inputs["Vector"])
    ramp = _ramp(nodes, links, noise.outputs["Fac"], (0.45, 0.47, 0.50), (0.80, 0.82, 0.85))
    links.new(ramp.outputs["Color"], bsdf.inputs["Base Color"])
    bsdf.inputs["Metallic"].default_value = 1.0
    bsdf.inputs["Roughness"].default_value = 0.25
    return mat


def scene_materials(bark: dict) -> dict:
    """Materials by the names render jobs use: bark, ground, post, wire, metal, noisy_metal, grey."""
    if bark.get("textures"):
        b = image_bark(bark["name"], bark["textures"]["color"], bark["textures"]["normal"],
                       bark["texture_scale"])
    else:
        b = procedural_bark(bark["name"])
    return {
        "bark": b,
        "ground": ground(),
        "post": plain("post", (0.25, 0.22, 0.18), roughness=0.8),
        "wire": plain("wire", (0.6, 0.6, 0.62), metallic=1.0, roughness=0.35),
        "metal": plain("box_metal", (0.75, 0.75, 0.78), metallic=1.0, roughness=0.3),
        "noisy_metal": noisy_metal(),
        "grey": plain("grey", (0.5, 0.5, 0.5), roughness=0.7),
    }
