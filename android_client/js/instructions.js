// Instruction rendering: the server's Instruction JSON (DESIGN.md) -> what the screen shows.
// Pure: the DOM code only copies these fields into elements.

export const ACTIONS = {
  move_left: { glyph: "←", label: "Move left", kind: "move" },
  move_right: { glyph: "→", label: "Move right", kind: "move" },
  move_up: { glyph: "↑", label: "Move up", kind: "move" },
  move_down: { glyph: "↓", label: "Move down", kind: "move" },
  move_forward: { glyph: "⇑", label: "Step forward", kind: "move" },
  move_back: { glyph: "⇓", label: "Step back", kind: "move" },
  turn_left: { glyph: "↶", label: "Turn left", kind: "turn" },
  turn_right: { glyph: "↷", label: "Turn right", kind: "turn" },
  tilt_up: { glyph: "⤒", label: "Tilt up", kind: "turn" },
  tilt_down: { glyph: "⤓", label: "Tilt down", kind: "turn" },
  roll_left: { glyph: "⟲", label: "Roll left", kind: "turn" },
  roll_right: { glyph: "⟳", label: "Roll right", kind: "turn" },
  hold: { glyph: "◎", label: "Hold still", kind: "hold" },
  capture: { glyph: "◉", label: "Capturing", kind: "capture" },
};

/** "32 cm" under a metre, "1.25 m" above. */
export function formatDistance(metres) {
  if (!Number.isFinite(metres)) return "";
  const m = Math.abs(metres);
  return m < 1 ? `${Math.round(m * 100)} cm` : `${m.toFixed(2)} m`;
}

/** "4°" (one decimal under 10 degrees). */
export function formatAngle(degrees) {
  if (!Number.isFinite(degrees)) return "";
  const d = Math.abs(degrees);
  return d < 10 ? `${d.toFixed(1)}°` : `${Math.round(d)}°`;
}

/** The text of one step: "Move left 32 cm". */
export function stepText(step) {
  const a = ACTIONS[step.action];
  const label = a ? a.label : String(step.action || "").replace(/_/g, " ");
  if (!Number.isFinite(step.amount) || step.action === "hold" || step.action === "capture") return label;
  const unit = step.unit === "deg" ? "°" : ` ${step.unit || ""}`;
  return `${label} ${Math.round(step.amount)}${unit}`.trim();
}

/**
 * Instruction -> {action, glyph, text, detail, amount, unit, tone, aligned, capture, secondary}.
 * tone is one of "capture" | "aligned" | "hold" | "move" | "turn" | "idle" (the CSS class of the panel).
 */
export function renderInstruction(instr) {
  if (!instr || typeof instr !== "object") {
    return { action: "none", glyph: "…", text: "Waiting for guidance", detail: "", amount: null, unit: null,
      tone: "idle", aligned: false, capture: false, secondary: [] };
  }
  const steps = Array.isArray(instr.steps) ? instr.steps.filter((s) => s && typeof s.action === "string") : [];
  let primary = steps[0] || null;
  if (instr.capture) primary = { action: "capture" };
  else if (!primary && instr.aligned) primary = { action: "hold" };
  const action = primary ? primary.action : "none";
  const meta = ACTIONS[action];
  const text = instr.capture ? "Hold still: capturing"
    : (typeof instr.text === "string" && instr.text) ? instr.text
    : primary ? stepText(primary) : "Waiting for guidance";
  const parts = [];
  // One number to act on: the total distance is shown only when it is what the big instruction says (a move on
  // one axis); "Move right 3 cm" above "off by 22 cm" reads as a contradiction (the rest is under "then:").
  const cm = Number.isFinite(instr.position_error_m) ? instr.position_error_m * 100 : null;
  const moveCm = primary && primary.unit === "cm" && Number.isFinite(primary.amount) ? primary.amount : null;
  const agrees = cm != null && (moveCm == null ? !(primary && primary.unit === "deg") || cm < 2
    : Math.abs(cm - moveCm) <= Math.max(2, 0.25 * moveCm));
  if (cm != null && (agrees || instr.aligned || instr.capture)) parts.push(formatDistance(instr.position_error_m));
  if (Number.isFinite(instr.angle_error_deg)) parts.push(formatAngle(instr.angle_error_deg));
  let tone = "idle";
  if (instr.capture) tone = "capture";
  else if (instr.aligned) tone = "aligned";
  else if (meta) tone = meta.kind;
  return {
    action,
    glyph: meta ? meta.glyph : "…",
    text,
    detail: parts.length ? `off by ${parts.join(" · ")}` : "",
    amount: primary && Number.isFinite(primary.amount) ? primary.amount : null,
    unit: primary && primary.unit ? primary.unit : null,
    tone,
    aligned: Boolean(instr.aligned),
    capture: Boolean(instr.capture),
    secondary: steps.slice(1).map(stepText),
  };
}

/**
 * Tracks alignment edges so the phone vibrates once when it becomes aligned, not on every reply.
 * update(aligned) -> true exactly on a false -> true transition.
 */
export class AlignmentEdge {
  constructor() { this.last = false; }
  update(aligned) {
    const rose = Boolean(aligned) && !this.last;
    this.last = Boolean(aligned);
    return rose;
  }
}
