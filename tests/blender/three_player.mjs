// Play a GLB's morph-target animation with three.js and print each vertex's position at the given times.
// usage: node three_player.mjs FILE.glb TIME [TIME...]   (three from tools/node_modules, pinned in tools/package.json)
//
// three's own CPU evaluation: GLTFLoader reads the file (KHR_mesh_quantization's normalized targets included),
// an AnimationMixer plays the mesh's weights clip, and Mesh.getVertexPosition applies morphTargetInfluences
// (relative targets, denormalized) to each vertex. Prints JSON:
//   {"clip": name, "duration": s, "morph_targets": T,
//    "primitives": [{"name": mesh name, "vertex_count": V, "positions": [[V x [x, y, z]] per TIME]}]}
// positions node-local, in glTF axes; one entry per morphed primitive (three makes a Mesh of each).
import { readFileSync } from "node:fs";

const three = await import(new URL("../../tools/node_modules/three/build/three.module.js", import.meta.url));
const { GLTFLoader } = await import(
  new URL("../../tools/node_modules/three/examples/jsm/loaders/GLTFLoader.js", import.meta.url)
);

const [file, ...timeArgs] = process.argv.slice(2);
const times = timeArgs.map(Number);
const bytes = readFileSync(file);
const arrayBuffer = bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength);

// Node has no image decoder (no document, no createImageBitmap): materials load without their textures,
// which play no part in the positions.
const loader = new GLTFLoader();
loader.register(() => ({ name: "vblend_no_images", loadTexture: () => Promise.resolve(null) }));
const gltf = await new Promise((resolve, reject) => loader.parse(arrayBuffer, "", resolve, reject));

const meshes = [];
gltf.scene.traverse((object) => {
  if (object.isMesh && object.morphTargetInfluences?.length) meshes.push(object);
});
if (meshes.length === 0) throw new Error(`${file}: no morphed mesh`);
const clips = gltf.animations.filter((clip) => clip.tracks.some((track) => track.name.endsWith(".morphTargetInfluences")));
if (clips.length !== 1) throw new Error(`${file}: ${clips.length} morph-weight clips, expected one`);
const [clip] = clips;

const positions = meshes.map(() => []);
for (const time of times) {
  // A fresh mixer per time, played once and held at its end (LoopRepeat would wrap the last frame to 0).
  const mixer = new three.AnimationMixer(gltf.scene);
  const action = mixer.clipAction(clip);
  action.setLoop(three.LoopOnce, 1);
  action.clampWhenFinished = true;
  action.play();
  mixer.update(time);
  meshes.forEach((mesh, m) => {
    const count = mesh.geometry.attributes.position.count;
    const vertex = new three.Vector3();
    const rows = new Array(count);
    for (let i = 0; i < count; i++) rows[i] = mesh.getVertexPosition(i, vertex).toArray();
    positions[m].push(rows);
  });
  mixer.stopAllAction();
  mixer.uncacheRoot(gltf.scene);
}

process.stdout.write(
  JSON.stringify({
    clip: clip.name,
    duration: clip.duration,
    morph_targets: meshes[0].morphTargetInfluences.length,
    primitives: meshes.map((mesh, m) => ({
      name: mesh.name,
      vertex_count: mesh.geometry.attributes.position.count,
      positions: positions[m],
    })),
  }),
);
