fn main() {
    println!("bench link: not implemented yet");
}
