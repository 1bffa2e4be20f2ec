import test from "node:test";
import assert from "node:assert/strict";
import { renderInstruction, formatDistance, formatAngle, stepText, ACTIONS, AlignmentEdge } from "../../android_client/js/instructions.js";

test("a move instruction gets its arrow, its text and the errors", () => {
  const r = renderInstruction({ aligned: false, capture: false, position_error_m: 0.32, angle_error_deg: 4.1,
    steps: [{ action: "move_left", amount: 32, unit: "cm" }, { action: "turn_right", amount: 4, unit: "deg" }],
    text: "Move left 32 cm" });
  assert.equal(r.action, "move_left");
  assert.equal(r.glyph, "←");
  assert.equal(r.text, "Move left 32 cm");
  assert.equal(r.detail, "off by 32 cm · 4.1°");
  assert.equal(r.amount, 32);
  assert.equal(r.unit, "cm");
  assert.equal(r.tone, "move");
  assert.deepEqual(r.secondary, ["Turn right 4°"]);
});

test("every action has a distinct glyph", () => {
  const glyphs = Object.values(ACTIONS).map((a) => a.glyph);
  assert.equal(new Set(glyphs).size, glyphs.length);
  assert.equal(Object.keys(ACTIONS).length, 14);
  for (const action of Object.keys(ACTIONS)) {
    const r = renderInstruction({ steps: [{ action, amount: 5, unit: action.startsWith("move") ? "cm" : "deg" }] });
    assert.equal(r.action, action);
    assert.equal(r.glyph, ACTIONS[action].glyph);
  }
  assert.equal(renderInstruction({ steps: [{ action: "turn_left", amount: 10, unit: "deg" }] }).tone, "turn");
});

test("aligned, hold and capture", () => {
  const hold = renderInstruction({ aligned: true, capture: false, steps: [{ action: "hold" }], text: "Hold still",
    position_error_m: 0.01, angle_error_deg: 0.5 });
  assert.equal(hold.tone, "aligned");
  assert.equal(hold.glyph, "◎");
  assert.equal(hold.aligned, true);
  const cap = renderInstruction({ aligned: true, capture: true, steps: [{ action: "capture" }], text: "Capture" });
  assert.equal(cap.tone, "capture");
  assert.equal(cap.capture, true);
  assert.equal(cap.glyph, "◉");
  const alignedNoSteps = renderInstruction({ aligned: true, capture: false, steps: [] });
  assert.equal(alignedNoSteps.action, "hold");
});

test("missing or odd input does not throw", () => {
  assert.equal(renderInstruction(null).tone, "idle");
  assert.equal(renderInstruction({}).text, "Waiting for guidance");
  const r = renderInstruction({ steps: [{ action: "spin_around", amount: 3, unit: "deg" }] });
  assert.equal(r.glyph, "…");
  assert.equal(r.text, "spin around 3°");
});

test("formatting", () => {
  assert.equal(formatDistance(0.324), "32 cm");
  assert.equal(formatDistance(1.254), "1.25 m");
  assert.equal(formatAngle(4.12), "4.1°");
  assert.equal(formatAngle(12.6), "13°");
  assert.equal(stepText({ action: "move_forward", amount: 12.4, unit: "cm" }), "Step forward 12 cm");
  assert.equal(stepText({ action: "hold" }), "Hold still");
});

test("vibration fires once per alignment", () => {
  const edge = new AlignmentEdge();
  assert.deepEqual([false, true, true, false, true].map((a) => edge.update(a)), [false, true, false, false, true]);
});

test("the detail never contradicts the big instruction's distance", () => {
  const r = renderInstruction({ aligned: false, capture: false, position_error_m: 0.22, angle_error_deg: 1.0,
    steps: [{ action: "move_right", amount: 3, unit: "cm" }, { action: "move_forward", amount: 21, unit: "cm" }],
    text: "Move right 3 cm" });
  assert.equal(r.text, "Move right 3 cm");
  assert.ok(!/22 cm/.test(r.detail), r.detail);
  assert.deepEqual(r.secondary, ["Step forward 21 cm"]);
  const aligned = renderInstruction({ aligned: true, capture: false, position_error_m: 0.015, angle_error_deg: 0.8, steps: [] });
  assert.match(aligned.detail, /2 cm|1\.5 cm|1 cm/);
});
