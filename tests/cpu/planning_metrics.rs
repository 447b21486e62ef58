//! Hand-derived cases for `metrics::planning`.

use opgp::eval::{ExactPlanning, PlanningRow};
use opgp::metrics::planning::*;
use opgp::shapes::{N_STEPS, PLAN_DT_S};

fn straight(v: f32, a: f32) -> [[f32; 3]; N_STEPS] {
    let mut p = [[0.0f32; 3]; N_STEPS];
    for (k, r) in p.iter_mut().enumerate() {
        let t = (k + 1) as f32 * PLAN_DT_S;
        *r = [v * t + 0.5 * a * t * t, 0.0, 0.0];
    }
    p
}

const ROUTE: [[f32; 2]; 2] = [[-10.0, 0.0], [200.0, 0.0]];

#[test]
fn displacement_errors_of_a_constant_offset_are_five() {
    let gt = straight(10.0, 0.0);
    let mut plan = gt;
    for p in plan.iter_mut() {
        p[0] += 3.0;
        p[1] += 4.0;
    }
    let (l2, ade) = displacement_errors(&plan, &gt, &[true; N_STEPS]);
    for e in l2 {
        assert!((e - 5.0).abs() < 1e-4);
    }
    assert!((ade - 5.0).abs() < 1e-4);
    // Invalid ground truth is skipped: only step 0 valid, error 5.
    let mut valid = [false; N_STEPS];
    valid[0] = true;
    let (l2, ade) = displacement_errors(&plan, &gt, &valid);
    assert!(l2.iter().all(|e| e.is_nan()) && (ade - 5.0).abs() < 1e-4);
}

#[test]
fn comfort_of_constant_acceleration_and_of_a_circle() {
    // x = v t + a t²/2: second differences are exactly a, jerk 0, no lateral part.
    let (acc, jerk, lat) = comfort(&straight(5.0, 2.0));
    assert!((acc - 2.0).abs() < 1e-2 && jerk.abs() < 0.1 && lat.abs() < 1e-3, "{acc} {jerk} {lat}");
    // Circle of radius 20 m at 10 m/s with the heading along the tangent: |a_lat| = v²/R = 5.
    let (r, v) = (20.0f32, 10.0f32);
    let mut plan = [[0.0f32; 3]; N_STEPS];
    for (k, p) in plan.iter_mut().enumerate() {
        let th = v * (k + 1) as f32 * PLAN_DT_S / r;
        *p = [r * th.sin(), r * (1.0 - th.cos()), th];
    }
    let (acc, _, lat) = comfort(&plan);
    assert!((lat - v * v / r).abs() < 0.1, "lateral {lat}");
    assert!(acc < 0.2, "longitudinal {acc}");
}

#[test]
fn off_route_is_more_than_five_metres() {
    let mut plan = straight(10.0, 0.0);
    assert!(!off_route(&plan, &ROUTE));
    plan[20][1] = 4.9;
    assert!(!off_route(&plan, &ROUTE));
    plan[20][1] = -5.1;
    assert!(off_route(&plan, &ROUTE));
    assert!((distance_to_polyline([3.0, 4.0], &[[0.0, 0.0], [0.0, 0.0]]) - 5.0).abs() < 1e-5);
}

#[test]
fn red_light_counts_passing_the_stop_station() {
    // 10 m/s for 5 s reaches 50 m: passes a line at 30 m, not one at 60 m; no light, no violation.
    let plan = straight(10.0, 0.0);
    assert!(red_light_violation(&plan, &ROUTE, Some(30.0)));
    assert!(!red_light_violation(&plan, &ROUTE, Some(60.0)));
    assert!(!red_light_violation(&plan, &ROUTE, None));
    // Stations are measured from the ego's projection, not the route start (bug 14).
    assert!((station_along(&ROUTE, [25.0, 1.0]) - 25.0).abs() < 1e-4);
}

#[test]
fn boxes_and_occupancy_collisions() {
    let a = Box2 { x: 0.0, y: 0.0, heading: 0.0, length: 4.0, width: 2.0 };
    assert!(a.overlaps(&Box2 { x: 3.9, ..a }));
    assert!(!a.overlaps(&Box2 { x: 4.1, ..a }));
    // A 2 x 2 box turned 45° reaches √2 m along x: at x = 3.3 its corner (1.89 m) is inside the
    // first box (which ends at 2 m); at x = 3.5 (2.09 m) it is not.
    let d = Box2 { x: 3.3, y: 0.0, heading: std::f32::consts::FRAC_PI_4, length: 2.0, width: 2.0 };
    assert!(a.overlaps(&d));
    assert!(!a.overlaps(&Box2 { x: 3.5, ..d }));
    // Boxes per step: an agent sitting at the plan's step 30 position.
    let plan = straight(10.0, 0.0);
    let mut boxes = vec![Vec::new(); N_STEPS];
    boxes[30].push(Box2 { x: plan[30][0] + 1.0, y: 0.5, heading: 0.3, length: 4.0, width: 2.0 });
    assert!(collides_with_boxes(&plan, [4.8, 2.0], &boxes));
    boxes[30][0].y = 5.0;
    assert!(!collides_with_boxes(&plan, [4.8, 2.0], &boxes));
    // Occupancy: a 3x3 block of pixels under the ego at t = 2 s (x = 20 m): 9 > 3 cells.
    let mut grid = vec![0.0f32; 5 * 128 * 128];
    let row = (96.0f32 - 1.6 * 20.0).round() as usize;
    for r in row - 1..=row + 1 {
        for c in 63..=65 {
            grid[128 * 128 + r * 128 + c] = 1.0;
        }
    }
    let occ = GtOccupancy { grid: &grid, min_cells: 3 };
    assert!(collides_with_occupancy(&plan, [4.8, 2.0], &occ));
    // The same block at t = 3 s is 10 m behind the ego then: no collision.
    let mut late = vec![0.0f32; 5 * 128 * 128];
    late[2 * 128 * 128..3 * 128 * 128].copy_from_slice(&grid[128 * 128..2 * 128 * 128]);
    assert!(!collides_with_occupancy(
        &plan,
        [4.8, 2.0],
        &GtOccupancy { grid: &late, min_cells: 3 }
    ));
}

#[test]
fn accumulator_rates_and_merge() {
    let gt = straight(10.0, 0.0);
    let mut off = gt;
    off[10][1] = 8.0;
    let valid = [true; N_STEPS];
    let sample = |plan: &[[f32; 3]; N_STEPS]| {
        evaluate(&PlanningSample {
            plan,
            gt: &gt,
            gt_valid: &valid,
            route: &ROUTE,
            red_light_station_m: Some(30.0),
            ego_size_m: [4.8, 2.0],
            gt_occupancy: None,
            gt_boxes: None,
        })
    };
    let (m_ok, m_off) = (sample(&gt), sample(&off));
    assert!(!m_ok.off_route && m_off.off_route && m_ok.red_light && m_ok.gt_red_light);
    let mut a = ExactPlanning::default();
    a.add(&m_ok);
    let mut b = ExactPlanning::default();
    b.add(&m_off);
    b.add(&m_off);
    let mut all = a;
    all.merge(&b);
    let mut seq = ExactPlanning::default();
    for m in [m_ok, m_off, m_off] {
        seq.add(&m);
    }
    assert_eq!(all, seq);
    let r = PlanningRow::of(&all);
    assert!(
        (r.off_route_rate_all - 2.0 / 3.0).abs() < 1e-9
            && (r.off_route_rate - 2.0 / 3.0).abs() < 1e-9
    );
    // Every ground truth runs the light, so the relative red-light rate has no denominator: 0.
    assert_eq!((r.red_light_rate_all, r.red_light_rate), (1.0, 0.0));
}
