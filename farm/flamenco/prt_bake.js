// SPDX-License-Identifier: GPL-3.0-or-later
//
// PRT Lighting bake as a Flamenco job type (docs/farm.md). Copy this file into
// the `scripts/` folder next to the flamenco-manager executable; the job type is
// then called `prt-bake`.
//
// A job is one task per share, `blender FILE --command prt bake --objects ...
// --chunk I/N --chunk-out PART`, and a merge task that depends on all of them,
// `blender --command prt merge PARTS... --blend FILE --output OUTPUT`. Every task
// runs the stock {blender} and {blenderArgs} variables, so each Worker needs the
// PRT Lighting extension installed in its Blender. The merged file is
// bit-identical to a bake in one process.
//
// The Manager applies no defaults and checks nothing for settings a submission
// leaves out (Blender's Flamenco add-on fills them in, a plain HTTP submission
// does not), so compileJob fills in and checks every setting itself.

const DEFAULT_SHARES = 8;
const MAX_SHARES = 256;
// `prt bake` options that the job sets itself: not allowed in bake_args
// (argparse also takes any unambiguous abbreviation of them).
const JOB_OPTIONS = ["--objects", "--output", "--report", "--chunk", "--chunk-out", "--workers"];

const JOB_TYPE = {
  label: "PRT Lighting Bake",
  description: "Bake PRT transfer in shares, one task each, then merge them into one .blend",
  settings: [
    {
      key: "objects", type: "string", required: true,
      eval: "','.join(o.name for o in C.selected_objects if o.type == 'MESH')",
      evalInfo: { showLinkButton: true, description: "The selected meshes" },
      description: "Comma-separated names of the meshes to bake",
    },
    {
      key: "shares", type: "int32", default: DEFAULT_SHARES, propargs: { min: 1, max: MAX_SHARES },
      description: "Number of bake tasks; the vertices are split evenly between them",
    },
    {
      key: "bake_args", type: "string", default: "",
      description: "Further `prt bake` options in shell syntax, e.g. --order 5 --rays 256 --seed 0",
    },
    {
      key: "output", type: "string", subtype: "file_path", required: true,
      eval: "str(Path(abspath('//'), Path(bpy.data.filepath).stem + '_prt.blend'))",
      evalInfo: { showLinkButton: true, description: "NAME_prt.blend beside the current file" },
      description: "Where the merged .blend is saved, on storage every Worker can write to",
    },
    {
      key: "blendfile", type: "string", required: true, visible: "web",
      description: "The .blend to bake, on shared storage (the Flamenco add-on fills this in)",
    },
  ],
};

function compileJob(job) {
  const s = job.settings;
  const blendfile = checkBlendfile(s.blendfile);
  const objects = checkObjects(s.objects);
  const shares = checkShares(s.shares);
  const bakeArgs = checkBakeArgs(s.bake_args);
  const output = checkOutput(s.output, blendfile);
  const parts = partsFolder(job, output);

  // Record what the job runs with, so that the job's settings show it.
  s.objects = objects.join(",");
  s.shares = shares;
  s.bake_args = text(s.bake_args, "bake_args");
  s.output = output;
  s.parts = parts;

  const merge = author.Task(`merge ${shares} shares`, "blender");
  const files = [];
  for (let i = 0; i < shares; i++) {
    const part = path.join(parts, `share_${i}.npz`);
    files.push(part);
    const task = author.Task(`bake share ${i}/${shares}`, "blender");
    task.addCommand(blenderCommand(blendfile, [
      "bake", "--objects", s.objects, ...bakeArgs, "--chunk", `${i}/${shares}`, "--chunk-out", part,
    ]));
    job.addTask(task);
    merge.addDependency(task);
  }
  // No blendfile before --command: merge opens --blend itself (Blender would
  // otherwise load the scene twice).
  merge.addCommand(blenderCommand("", ["merge", ...files, "--blend", blendfile, "--output", output]));
  job.addTask(merge);
}

function blenderCommand(blendfile, prtArgs) {
  return author.Command("blender-render", {
    exe: "{blender}",
    exeArgs: "{blenderArgs}",
    argsBefore: [],
    blendfile: blendfile,
    args: ["--command", "prt", ...prtArgs],
  });
}

// --- the settings, filled in and checked -------------------------------------

function text(value, key) {
  if (value === undefined || value === null) return "";
  if (typeof value !== "string") {
    throw `${key}: expected text, got ${JSON.stringify(value)}`;
  }
  return value.trim();
}

function checkBlendfile(value) {
  const blendfile = text(value, "blendfile");
  if (!blendfile) {
    throw "blendfile: give the .blend to bake (a path on storage every Worker can read)";
  }
  if (!blendfile.toLowerCase().endsWith(".blend")) {
    throw `blendfile: '${blendfile}' is not a .blend file`;
  }
  return checkFullPath(blendfile, "blendfile");
}

// The Workers run in folders of their own: a relative path means nothing there.
// (A path may start with a Manager variable, e.g. {jobs}/scene.blend.)
function checkFullPath(value, key) {
  if (!/^([\/\\]|[A-Za-z]:[\/\\]|\{)/.test(value)) {
    throw `${key}: '${value}' is a relative path; give the full path, on storage every Worker shares`;
  }
  return value;
}

function checkObjects(value) {
  const names = text(value, "objects").split(",").map((n) => n.trim()).filter((n) => n.length);
  if (!names.length) {
    throw "objects: name the meshes to bake, comma-separated (e.g. Suzanne,Ground)";
  }
  const seen = new Set();
  for (const name of names) {
    if (seen.has(name)) throw `objects: '${name}' is named twice`;
    seen.add(name);
  }
  return names;
}

function checkShares(value) {
  if (value === undefined || value === null || value === "") return DEFAULT_SHARES;
  const shares = typeof value === "string" ? Number(value.trim()) : value;
  if (typeof shares !== "number" || !Number.isInteger(shares) || shares < 1) {
    throw `shares: the number of bake tasks must be a whole number of at least 1, got ${JSON.stringify(value)}`;
  }
  if (shares > MAX_SHARES) {
    throw `shares: ${shares} bake tasks is more than ${MAX_SHARES}; each task loads the whole scene ` +
      "and the merge names every part on its command line, so use fewer";
  }
  return shares;
}

function checkBakeArgs(value) {
  const given = text(value, "bake_args");
  let args;
  try {
    args = given ? shellSplit(given) : [];
  } catch (err) {
    throw `bake_args: cannot split '${given}' the way a shell would (${err})`;
  }
  for (let i = 0; i < args.length; i++) {
    const arg = args[i];
    if (!arg.startsWith("--")) continue;
    const name = arg.split("=")[0];
    const taken = JOB_OPTIONS.find((option) => name.length > 2 && option.startsWith(name));
    if (taken) {
      throw `bake_args: '${arg}' would set ${taken}, which the job sets itself ` +
        "(from the objects, shares and output settings)";
    }
    const mode = name === "--mode" ? args[i + 1] : (arg.startsWith("--mode=") ? arg.slice(7) : "");
    if (String(mode || "").toUpperCase() === "INTERREFLECTED") {
      throw "bake_args: --mode INTERREFLECTED cannot be baked in shares (bounce light needs the " +
        "whole scene's transfer); bake it in one process, or use SHADOWED or UNSHADOWED";
    }
  }
  return args;
}

function checkOutput(value, blendfile) {
  let output = text(value, "output");
  if (!output) {
    const stem = path.stem(blendfile).replace(/\.flamenco$/, "");
    output = path.join(path.dirname(blendfile), `${stem}_prt.blend`);
  }
  if (!output.toLowerCase().endsWith(".blend")) {
    throw `output: '${output}' is not a .blend file name`;
  }
  checkFullPath(output, "output");
  if (output === blendfile) {
    throw "output: give another path than blendfile (the shares bake from that file; " +
      "the merge must not overwrite it)";
  }
  return output;
}

// Each job's own folder for its parts, beside the output: the output's name, the
// job's submission time and the start of its id, e.g.
// prt_parts/scene_prt_2026-12-17_104250_10784edc. The parts stay after the merge
// (so that it can be re-run); delete the folder when the job is done.
function partsFolder(job, output) {
  const id = String(job.jobID).slice(0, 8);
  const name = `${path.stem(output)}_${formatTimestampLocal(job.created)}_${id}`;
  return path.join(path.dirname(output), "prt_parts", name);
}
